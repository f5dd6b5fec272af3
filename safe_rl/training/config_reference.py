"""The config reference (``docs/config.md``), generated from the config classes themselves.

Every key of an experiment file (:class:`~safe_rl.training.config.ExperimentConfig` and the
sections it nests), of a suite file (:class:`~safe_rl.training.config.SuiteConfig`) and every
class attribute a system sets (:class:`~safe_rl.systems.base.ControlAffineSystem`) gets one row:
key, type, default, unit and meaning. The meaning is the field's own documentation in the source:
its attribute docstring (the string right below it, which the API pages show), else a ``#:``
comment above it, else a comment on its line. The type and default come from the dataclass (the
defaults as an ``ExperimentConfig()`` holds them: its integrator is not ``IntegratorConfig()``'s),
the units from :data:`UNITS`. ``scripts/config_reference.py`` writes the page;
``tests/test_config_reference.py`` fails when a field has no meaning or unit, or when the page
differs from what :func:`config_reference` gives.

Examples:
    >>> from safe_rl.training.config import CaclaConfig
    >>> field_docs(CaclaConfig)["actor_init"].startswith("Initial actor output")
    True
    >>> "| `cacla.actor_init` |" in config_reference()
    True
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import io
import math
import re
import textwrap
import tokenize
import types
import typing
from typing import Any, Literal

from safe_rl.integration.integrator import IntegratorConfig
from safe_rl.systems.base import ControlAffineSystem
from safe_rl.training.config import (CaclaConfig, ExperimentConfig, RBFConfig, SarsaConfig,
                                     SuiteConfig)

#: the unit of every numeric key ("1": a pure number; "count" and the like: what is counted);
#: a key that is not a number has none. The test requires an entry for every numeric field.
UNITS: dict[str, str] = {
    "runs": "count",
    "trials": "trials per run",
    "gamma": "1 (per decision)",
    "seed": "—",
    "paper_end_time": "s",
    "checkpoint_every": "trials",
    "system_params": "the system's own",
    "integrator.rtol": "1 (relative)",
    "integrator.atol": "state units",
    "integrator.substeps": "per decision interval",
    "integrator.chunk": "substeps",
    "rbf.centers": "units per state coordinate",
    "rbf.width_scale": "grid spacings",
    "rbf.periodic_offset": "grid spacings",
    "sarsa.alpha": "1",
    "sarsa.epsilon_start": "probability",
    "sarsa.epsilon_end": "probability",
    "sarsa.values": "param_unit",
    "sarsa.q_init": "reward (−1 per decision)",
    "cacla.alpha_critic": "1",
    "cacla.alpha_actor": "1",
    "cacla.sigma_start": "units of w (not scaled)",
    "cacla.sigma_end": "units of w (not scaled)",
    "cacla.actor_init": "param_unit",
    "suite.baselines": "param_unit",
    "system.control_dim": "count",
    "system.periods": "state units",
    "system.decision_interval": "s",
    "system.max_steps": "decisions",
    "system.param_unit": "units of w",
    "system.feature_box": "state units",
    "system.filter_band": "units of L̇",
    "integrator.lyapunov_slack": "units of L",
}

#: what the reference says of fields whose own source documents them tersely or not at all, before
#: the source's text (only for classes outside ``safe_rl.training``)
SUPPLEMENT: dict[str, str] = {
    "integrator.method": "``rk4``: fixed steps (``substeps`` per decision interval), fixed cost; ``dopri5``: "
                         "adaptive Dormand–Prince to ``rtol``/``atol``.",
    "integrator.rtol": "dopri5's relative tolerance (any the integrator accepts: its CLF-aware step acceptance keeps "
                       "L from rising whatever the tolerance).",
    "integrator.atol": "dopri5's absolute tolerance.",
    "integrator.substeps": "RK4 steps per decision interval;",
    "integrator.chunk": "a divisor of `substeps`;",
}

#: the sections of an experiment file, in the page's order: (key prefix, class)
EXPERIMENT_SECTIONS: tuple[tuple[str, type], ...] = (
    ("", ExperimentConfig), ("integrator.", IntegratorConfig), ("rbf.", RBFConfig), ("sarsa.", SarsaConfig),
    ("cacla.", CaclaConfig))


def field_docs(cls: type) -> dict[str, str]:
    """The documentation of every annotated attribute in ``cls``'s own body, by name.

    Its attribute docstring (a string literal right below it), else the ``#:`` comment lines
    right above it, else the comment on its last line; one line of text each (``""``: none).

    Examples:
        >>> from safe_rl.systems.base import ControlAffineSystem
        >>> "Seconds between two decisions" in field_docs(ControlAffineSystem)["decision_interval"]
        True
    """
    source = textwrap.dedent(inspect.getsource(cls))
    comments: dict[int, str] = {}
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            comments[tok.start[0]] = tok.string
    lines = source.splitlines()
    body = ast.parse(source).body[0].body
    docs: dict[str, str] = {}
    for k, node in enumerate(body):
        if not (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)):
            continue
        text = ""
        nxt = body[k + 1] if k + 1 < len(body) else None
        if (isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
                and isinstance(nxt.value.value, str)):
            text = nxt.value.value
        else:
            above, line = [], node.lineno - 1
            while line >= 1 and lines[line - 1].lstrip().startswith("#:"):
                above.insert(0, lines[line - 1].lstrip()[2:].strip())
                line -= 1
            if above:
                text = " ".join(above)
            elif node.end_lineno in comments:
                text = comments[node.end_lineno].lstrip("#").strip()
        docs[node.target.id] = " ".join(text.split())
    return docs


def type_name(kind: Any) -> str:
    """How a config file writes a value of the annotation ``kind`` (what the loader accepts).

    Examples:
        >>> type_name(list[float]), type_name(float | None), type_name(Literal["a", "b"])
        ('list of numbers', 'number or null', "'a' or 'b'")
    """
    origin = typing.get_origin(kind)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(kind) if a is not type(None)]
        return " or ".join(type_name(a) for a in args) + (" or null" if len(args) < len(typing.get_args(kind)) else "")
    if origin is Literal:
        return " or ".join(repr(v) for v in typing.get_args(kind))
    if origin in (list, tuple):
        inner = typing.get_args(kind)[0] if typing.get_args(kind) else Any
        name = type_name(inner)
        return f"list of {name}s" if name.isalpha() else f"list of ({name})"
    if origin is dict:
        return "mapping: name → number, flag or name"
    if dataclasses.is_dataclass(kind):
        return "mapping (section)"
    return {bool: "true or false", int: "integer", float: "number", str: "string"}.get(kind, str(kind))


def _numeric(kind: Any) -> bool:
    """Whether a value of ``kind`` is (or holds) a number, and so needs a unit."""
    if kind in (int, float):
        return True
    if typing.get_origin(kind) is dict:
        return True
    return any(_numeric(a) for a in typing.get_args(kind) if a is not type(None)) if typing.get_origin(kind) else False


def yaml_value(value: Any) -> str:
    """A default as YAML writes it.

    Examples:
        >>> yaml_value(True), yaml_value(None), yaml_value([0.5, 1]), yaml_value("rk4"), yaml_value(1e-9)
        ('true', 'null', '[0.5, 1]', '"rk4"', '1e-09')
    """
    if isinstance(value, bool):
        return "true" if value else "false"
    if value is None:
        return "null"
    if isinstance(value, str):
        return f'"{value}"'
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else str(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(yaml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k}: {yaml_value(v)}" for k, v in value.items()) + "}"
    return str(value)


@dataclasses.dataclass(frozen=True)
class Entry:
    """One row of the reference."""

    key: str
    type: str
    default: str
    unit: str
    meaning: str
    numeric: bool


def config_entries(cls: type, instance: Any, prefix: str = "") -> list[Entry]:
    """The rows of one config class: every field of ``cls`` with its default as ``instance`` holds it
    (nested sections are rows of type ``mapping (section)``; their fields are their own table)."""
    hints = typing.get_type_hints(cls)
    docs = field_docs(cls)
    rows = []
    for f in dataclasses.fields(cls):
        kind, value = hints[f.name], getattr(instance, f.name)
        key = prefix + f.name
        default = "see below" if dataclasses.is_dataclass(kind) else yaml_value(value)
        meaning = " ".join(t for t in (SUPPLEMENT.get(key, ""), docs.get(f.name, "")) if t)
        rows.append(Entry(key, type_name(kind), default, UNITS.get(key, ""), meaning, _numeric(kind)))
    return rows


#: the class attributes a system sets (``state_dim`` follows from ``state_names``)
SYSTEM_ATTRIBUTES = ("state_names", "control_dim", "periods", "decision_interval", "max_steps", "param_unit",
                     "feature_box", "filter_band")


def system_entries() -> list[Entry]:
    """The rows of :class:`~safe_rl.systems.base.ControlAffineSystem`'s class attributes (with the
    base class's values as defaults)."""
    hints = typing.get_type_hints(ControlAffineSystem)
    docs = field_docs(ControlAffineSystem)
    rows = []
    for name in [n for n in docs if n in SYSTEM_ATTRIBUTES] + [n for n in docs if n not in SYSTEM_ATTRIBUTES]:
        key = f"system.{name}"
        rows.append(Entry(name, f"`{inspect.formatannotation(hints[name])}`", repr(getattr(ControlAffineSystem, name)),
                          UNITS.get(key, ""), docs[name], _numeric(hints[name])))
    return rows


def all_entries() -> dict[str, list[Entry]]:
    """Every table of the page: ``experiment``, its sections, ``suite`` and ``system``."""
    exp = ExperimentConfig()
    tables = {}
    for prefix, cls in EXPERIMENT_SECTIONS:
        instance = exp if not prefix else getattr(exp, prefix[:-1])
        tables[prefix[:-1] or "experiment"] = config_entries(cls, instance, prefix)
    tables["suite"] = [dataclasses.replace(e, unit=UNITS.get(f"suite.{e.key}", ""))
                       for e in config_entries(SuiteConfig, SuiteConfig())]
    tables["system"] = system_entries()
    return tables


_ROLE = re.compile(r":[a-z]+:`~?([\w.]+)`")


def markdown_text(text: str) -> str:
    """Docstring markup as Markdown: ``code`` and Sphinx roles become code spans, and ``|`` is
    escaped (a table cell).

    Examples:
        >>> markdown_text("see :class:`~safe_rl.systems.base.ControlAffineSystem` and ``x | y``")
        'see `ControlAffineSystem` and `x \\\\| y`'
    """
    text = _ROLE.sub(lambda m: f"`{m.group(1)}`" if "~" not in m.group(0) else f"`{m.group(1).rsplit('.', 1)[-1]}`",
                     text)
    return text.replace("``", "`").replace("|", "\\|")


def reference_problems(tables: dict[str, list[Entry]] | None = None) -> list[str]:
    """What the reference lacks: a row without a meaning, a numeric row without a unit, a unit or
    supplement naming no row, a nested config section without a table (``[]``: nothing).

    Examples:
        >>> reference_problems()
        []
    """
    tables = all_entries() if tables is None else tables
    problems = []
    keys = set()
    for name, rows in tables.items():
        for r in rows:
            full = f"{name}.{r.key}" if name in ("suite", "system") else r.key
            keys.add(full)
            if not r.meaning:
                problems.append(f"{full} has no meaning (document the field in its class)")
            if r.numeric and not r.unit:
                problems.append(f"{full} has no unit (add it to UNITS)")
    problems += [f"UNITS names {k}, which is no key" for k in UNITS if k not in keys]
    problems += [f"SUPPLEMENT names {k}, which is no key" for k in SUPPLEMENT if k not in keys]
    sections = {prefix for prefix, _ in EXPERIMENT_SECTIONS}
    for prefix, cls in EXPERIMENT_SECTIONS:
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if dataclasses.is_dataclass(hints[f.name]) and f"{prefix}{f.name}." not in sections:
                problems.append(f"section {prefix}{f.name} has no table (add it to EXPERIMENT_SECTIONS)")
    return problems


def _cell(text: str) -> str:
    return markdown_text(text) or "—"


def _table(rows: list[Entry]) -> str:
    out = ["| key | type | default | unit | meaning |", "| --- | --- | --- | --- | --- |"]
    for r in rows:
        default = "see below" if r.default == "see below" else f"`{r.default}`"
        out.append(f"| `{r.key}` | {_cell(r.type)} | {_cell(default)} | {r.unit or '—'} | {_cell(r.meaning)} |")
    return "\n".join(out)


HEADER = """# Config reference

<!-- generated by scripts/config_reference.py from the config classes; do not edit by hand -->

Every key of an experiment file (`configs/cacla.yaml` is one), of a suite file
(`configs/table1.yaml`), and every class attribute a system sets. A config is strict YAML:
an unknown key, a wrong type or an impossible value is one error naming the file and the key
(a syntax error names its line), and `safe-rl` exits with status 2. A sweep file sets the
same keys by dotted path (`rbf.width_scale`, `cacla.actor_init`): [sweeps.md](sweeps.md).

**Units.** `sarsa.values`, `cacla.actor_init` and a suite's `baselines` are in units of the
system's `param_unit`: the agent's `w` is the value times `param_unit` (the pendulum's
`param_unit` is its torque bound `u_max`, the double integrator's and the cart-pole's 1, so
there the values are `w` itself). `cacla.sigma_start` and `cacla.sigma_end` are not scaled:
the exploration noise is added to `w` as it is, in `w`'s own units. Times are in seconds,
`gamma` discounts per decision (the system's `decision_interval`).
"""


def config_reference() -> str:
    """The Markdown of ``docs/config.md``."""
    t = all_entries()
    parts = [HEADER, "## Experiment file\n\nThe top level of an experiment file "
             "([`ExperimentConfig`](api.md#safe_rl.training.config.ExperimentConfig)).\n", _table(t["experiment"])]
    intros = {
        "integrator": "How each decision interval is integrated. The defaults are an experiment's (native RK4, "
                      "compiled where the native kernel cannot run), not those of `IntegratorConfig()` "
                      "(`dopri5`), which `safe-rl evaluate` and the gymnasium ids start from.",
        "rbf": "The grid of Gaussian units of the value and policy networks, over the system's `feature_box`.",
        "sarsa": "Read when `algorithm: sarsa`.",
        "cacla": "Read when `algorithm: cacla`.",
    }
    for name in ("integrator", "rbf", "sarsa", "cacla"):
        parts += [f"## `{name}:`\n\n{intros[name]}\n", _table(t[name])]
    parts += ["## Suite file\n\nA file with an `experiments` list (`safe-rl reproduce --config`).\n",
              _table(t["suite"])]
    parts += ["## System attributes\n\nWhat a [`ControlAffineSystem`](api.md#safe_rl.systems.base.ControlAffineSystem) "
              "subclass sets as class (or instance) attributes, with the base class's defaults; the methods it "
              "implements are on the [API page](api.md) and in [systems.md](systems.md#your-own-system).\n",
              _table(t["system"])]
    return "\n\n".join(p.strip("\n") for p in parts) + "\n"
