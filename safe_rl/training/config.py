"""Typed experiment configs, loaded strictly from YAML.

Every field is documented next to it. Loading rejects unknown keys, wrong types and impossible
values with one message naming the key and the file (``ConfigError``); the CLI prints it and
exits with status 2. A config is read only from a regular file of at most
:data:`MAX_FILE_BYTES` (:func:`safe_rl.files.read_regular_file`: a directory, FIFO, socket or device is
refused before anything is read).
"""

from __future__ import annotations

import dataclasses
import math
import re
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml

from safe_rl.files import read_regular_file
from safe_rl.integration.integrator import IntegratorConfig
from safe_rl.modules.rbf import check_grid_options
from safe_rl.objectives.linear import check_discount


class ConfigError(ValueError):
    """A config file is malformed; the message names the file and the key."""




@dataclass
class SarsaConfig:
    """SARSA (paper Section 3.3)."""

    alpha: float = 0.3
    """Learning rate α of eq. 3."""
    epsilon_start: float = 0.1
    """ε-greedy exploration at trial 1, falling linearly to ``epsilon_end`` at the last trial."""
    epsilon_end: float = 0.0
    """ε-greedy exploration at the last trial."""
    values: list[float] = field(default_factory=lambda: [0.5, 1.0])
    """The parameters ``w`` the agent chooses among, in units of the system's ``param_unit`` (the
    pendulum's: ``u_max``)."""
    tie_break: Literal["random", "first"] = "random"
    """Greedy ties (all of ``Q`` starts equal): broken at random, or toward the lowest index."""
    q_init: float = 0.0
    """Initial ``Q`` of every action, as the mean over the feature box (equal weights); a return,
    in the reward's units (−1 per decision)."""

    def validate(self) -> None:
        _check(0 < self.alpha <= 1, "alpha", "must lie in (0, 1]")
        _check(0 <= self.epsilon_end <= self.epsilon_start <= 1, "epsilon_start",
               "and epsilon_end must satisfy 0 <= epsilon_end <= epsilon_start <= 1")
        _check(len(self.values) >= 1 and all(v > 0 and math.isfinite(v) for v in self.values), "values",
               "must be a non-empty list of finite numbers > 0")
        _check(math.isfinite(self.q_init) and abs(self.q_init) <= 1e6, "q_init", "must be a finite number in [-1e6, 1e6]")


@dataclass
class CaclaConfig:
    """CACLA (paper Sections 1.1.1 and 3.3)."""

    alpha_critic: float = 0.3
    """Critic learning rate α_V of eq. 6."""
    alpha_actor: float = 0.1
    """Actor learning rate α_π of eq. 9."""
    sigma_start: float = 0.225
    """Gaussian exploration σ (eq. 8) at trial 0, falling linearly to ``sigma_end`` at the last
    trial; in the units of ``w`` itself (added to the actor's output as it is, not scaled by
    ``param_unit``)."""
    sigma_end: float = 0.0
    """Gaussian exploration σ at the last trial, in the units of ``w`` (like ``sigma_start``)."""
    actor_init: float = 0.5
    """Initial actor output, in units of the system's ``param_unit`` (the pendulum's: ``u_max``;
    the paper is silent)."""
    actor_target: Literal["applied", "sent"] = "applied"
    """Learn toward the ``w`` the safety transform applied, or toward the raw sample sent."""

    def validate(self) -> None:
        _check(0 < self.alpha_critic <= 1, "alpha_critic", "must lie in (0, 1]")
        _check(0 < self.alpha_actor <= 1, "alpha_actor", "must lie in (0, 1]")
        _check(0 <= self.sigma_end <= self.sigma_start, "sigma_start", "and sigma_end must satisfy 0 <= end <= start")
        _check(math.isfinite(self.actor_init), "actor_init", "must be finite")
        _check(self.actor_target in ("applied", "sent"), "actor_target", "must be 'applied' or 'sent'")


@dataclass
class RBFConfig:
    """The grid of Gaussian units (paper eq. 17–18, Section 3.3)."""

    centers: list[int] = field(default_factory=lambda: [34, 31])
    """Units per state dimension, one entry per state coordinate, spread over the system's
    ``feature_box`` (the pendulum's 34 × 31 = 1054)."""
    width_scale: float = 1.0
    """Unit width: ``σ_j = (width_scale · spacing_j)²``, see REPRODUCTION.md."""
    normalize: bool = False
    """Divide the activations by their sum."""
    periodic_offset: float = 0.0
    """On a periodic coordinate (an angle), the first centre lies at ``low + offset · spacing``
    (0.5: between the grid points)."""

    def validate(self) -> None:
        _check(len(self.centers) >= 1 and all(isinstance(c, int) and c >= 1 for c in self.centers), "centers",
               "must be a list of positive integers")
        check_grid_options(self.width_scale, self.periodic_offset)  # the grid's own rule
        _check(self.width_scale <= 100, "width_scale", "must be <= 100 in a config (wider units see the whole box)")


@dataclass
class ExperimentConfig:
    """One experiment of Table 1: an algorithm, its hyperparameters, ``runs`` independent lanes."""

    name: str = "experiment"
    """The experiment's name: it names the run's folder (``OUT/NAME/``) and its rows."""
    algorithm: Literal["sarsa", "cacla"] = "cacla"
    """The learner: ``sarsa`` (discrete ``w``, :class:`SarsaConfig`) or ``cacla`` (continuous ``w``,
    :class:`CaclaConfig`)."""
    system: str = "pendulum"
    """A registered name, ``"module:ClassName"`` (looked up beside the config file first, then in
    the current folder, then on the import path), or a ``safe_rl.systems`` entry point."""
    system_params: dict[str, Any] = field(default_factory=dict)
    """Keyword arguments of the system's constructor (names to numbers, flags or names), in the
    system's own units."""
    runs: int = 20
    """Independent runs, trained as lanes of one batched env."""
    trials: int = 1000
    """Trials per run; the last one is greedy (no exploration), so at least 2."""
    gamma: float = 0.5
    """Discount γ per decision."""
    seed: int = 0
    """Seed of the run's random streams (exploration, tie breaks)."""
    paper_end_time: float | None = None
    """The paper's Table 1 end-time for this experiment, for the report (``null``: none)."""
    checkpoint_every: int = 50
    """Trials (of the slowest lane) between two checkpoints."""
    compile: bool = False
    """Run each training step under ``torch.compile`` (the first step of each lane count compiles
    once, cold or from the cache: docs/speed.md): one graph with a native or a compiled torch
    Dormand–Prince interval, two around any other torch interval; the numbers are those of the
    eager step up to rounding."""
    integrator: IntegratorConfig = field(
        default_factory=lambda: IntegratorConfig(method="rk4", compile=True, native=True))
    """How each decision interval is integrated (:class:`~safe_rl.integration.integrator.IntegratorConfig`)."""
    rbf: RBFConfig = field(default_factory=RBFConfig)
    """The RBF grid of the value and policy networks (:class:`RBFConfig`)."""
    sarsa: SarsaConfig = field(default_factory=SarsaConfig)
    """SARSA's settings, read when ``algorithm: sarsa`` (:class:`SarsaConfig`)."""
    cacla: CaclaConfig = field(default_factory=CaclaConfig)
    """CACLA's settings, read when ``algorithm: cacla`` (:class:`CaclaConfig`)."""

    def validate(self) -> None:
        _check(isinstance(self.name, str) and NAME_PATTERN.fullmatch(self.name) is not None, "name",
               f"must be 1-{MAX_NAME} letters, digits, '.', '_' or '-', not starting with '.' "
               "(it names the run's folder)")
        _check(self.algorithm in ("sarsa", "cacla"), "algorithm", "must be 'sarsa' or 'cacla'")
        _check(1 <= self.runs <= MAX_RUNS, "runs", f"must lie in [1, {MAX_RUNS}]")
        _check(2 <= self.trials <= MAX_TRIALS, "trials",
               f"must lie in [2, {MAX_TRIALS}], got {self.trials!r}: exploration falls linearly from its start "
               "value at the first trial to its end value at the last (the greedy one), which takes two")
        check_discount(self.gamma)
        _check(0 <= self.seed < 2**63, "seed", "must lie in [0, 2**63)")
        _check(self.checkpoint_every >= 1, "checkpoint_every", "must be >= 1")
        _check(self.paper_end_time is None or (math.isfinite(self.paper_end_time) and self.paper_end_time > 0),
               "paper_end_time", "must be a finite number > 0")
        from safe_rl.systems.registry import make_system, resolve_system

        try:
            resolve_system(self.system)
        except ValueError as err:
            raise ValueError(f"system: {err}") from None
        for name in ("integrator", "rbf", "sarsa", "cacla"):
            try:
                getattr(self, name).validate()
            except ValueError as err:
                raise ValueError(f"{name}.{err}") from None
        try:
            system = make_system(self.system, **self.system_params)
        except (ValueError, TypeError) as err:
            raise ValueError(f"system_params: {err}") from None
        units = math.prod(self.rbf.centers) * max(len(self.sarsa.values), 2)
        _check(len(self.rbf.centers) == system.state_dim, "rbf.centers",
               f"needs one entry per state dimension of {self.system} ({system.state_dim})")
        _check(units * self.runs <= MAX_WEIGHTS, "rbf.centers",
               f"and runs ask for {units * self.runs:,} weights; at most {MAX_WEIGHTS:,} are allowed")

    def quick(self, runs: int = 2, trials: int = 5) -> ExperimentConfig:
        """A few runs × a few trials of the same experiment (smoke tests).

        It integrates with the native RK4 and compiles nothing, neither the step nor the interval
        (the eager dopri5 where the system has no native closed loop: the cheapest choice when
        nothing is compiled).
        """
        from safe_rl.systems.registry import make_system

        has_native = make_system(self.system, **self.system_params).native_system() is not None
        integrator = (IntegratorConfig(method="rk4", substeps=self.integrator.substeps, chunk=self.integrator.chunk,
                                       compile=False, native=True) if has_native
                      else IntegratorConfig(method="dopri5", compile=False))
        return dataclasses.replace(self, runs=min(self.runs, runs), trials=trials,
                                   checkpoint_every=min(self.checkpoint_every, 2), integrator=integrator,
                                   compile=False)


@dataclass
class SuiteConfig:
    """A file that names several experiment files (relative to itself)."""

    name: str = "suite"
    """The suite's name."""
    experiments: list[str] = field(default_factory=list)
    """Experiment files, relative to the suite file."""
    baselines: list[float] = field(default_factory=lambda: [1.0, 0.5])
    """Constant-``w`` controllers tabulated beside the learners, in units of the system's
    ``param_unit``."""


#: limits that keep a config from asking for more than a machine can give (each error names them)
MAX_RUNS = 10_000
MAX_TRIALS = 1_000_000
MAX_WEIGHTS = 200_000_000  # RBF weights over all lanes (1.6 GB in float64)
MAX_NAME = 100
NAME_PATTERN = re.compile(rf"[A-Za-z0-9_-][A-Za-z0-9._-]{{0,{MAX_NAME - 1}}}")
MAX_FILE_BYTES = 1_000_000  # a config is a few hundred bytes
MAX_DEPTH = 20  # nesting of mappings and lists


def _short(value: Any, limit: int = 80) -> str:
    """``repr(value)`` cut to ``limit`` characters (error messages stay one readable line)."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _check(ok: bool, key: str, message: str) -> None:
    if not ok:
        raise ValueError(f"{key} {message}")


# ---- strict YAML loading -----------------------------------------------------------------------
def _coerce(value: Any, kind: Any, key: str) -> Any:
    """Check ``value`` against the annotation ``kind``; build nested dataclasses."""
    origin = typing.get_origin(kind)
    if dataclasses.is_dataclass(kind):
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a mapping, got {type(value).__name__}")
        return _build(kind, value, key + ".")
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(kind)
        if value is None and type(None) in args:
            return None
        return _coerce(value, next(a for a in args if a is not type(None)), key)
    if origin is Literal:
        if value not in typing.get_args(kind):
            raise ConfigError(f"{key}: expected one of {list(typing.get_args(kind))}, got {_short(value)}")
        return value
    if origin is list:
        if not isinstance(value, list):
            raise ConfigError(f"{key}: expected a list, got {type(value).__name__}")
        (item,) = typing.get_args(kind)
        return [_coerce(v, item, f"{key}[{i}]") for i, v in enumerate(value)]
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a mapping, got {type(value).__name__}")
        for k, v in value.items():  # system parameters: names, and plain finite numbers or flags
            if not isinstance(k, str):
                raise ConfigError(f"{key}: keys must be names, got {_short(k)}")
            if isinstance(v, float) and not math.isfinite(v):
                raise ConfigError(f"{key}.{k}: expected a finite number, got {v!r}")
            if not isinstance(v, (bool, int, float, str)):
                raise ConfigError(f"{key}.{k}: expected a number, a flag or a name, got {type(v).__name__}")
        return dict(value)
    if kind is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{key}: expected true or false, got {_short(value)}")
        return value
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{key}: expected an integer, got {_short(value)}")
        return value
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{key}: expected a number, got {_short(value)}")
        if not math.isfinite(value):
            raise ConfigError(f"{key}: expected a finite number, got {value!r}")
        return float(value)
    if kind is str:
        if not isinstance(value, str):
            raise ConfigError(f"{key}: expected a string, got {_short(value)}")
        return value
    return value


def _build(cls, data: dict, prefix: str = ""):
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    for key in data:
        if key not in names:
            raise ConfigError(f"unknown key {_short(prefix + str(key))} (known: {', '.join(sorted(names))})")
    kwargs = {k: _coerce(v, hints[k], prefix + k) for k, v in data.items()}
    return cls(**kwargs)


class _StrictLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that refuses duplicate keys and aliases (a config needs neither, and
    aliases let a few bytes expand into gigabytes)."""

    def compose_node(self, parent, index):
        if self.check_event(yaml.events.AliasEvent):
            event = self.peek_event()
            raise ConfigError(f"line {event.start_mark.line + 1}: aliases (*name) are not allowed in a config")
        if self.depth > MAX_DEPTH:
            raise ConfigError(f"nested deeper than {MAX_DEPTH} levels")
        self.depth += 1
        try:
            return super().compose_node(parent, index)
        finally:
            self.depth -= 1

    def construct_mapping(self, node, deep=False):
        seen = set()
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)
            try:
                duplicate = key in seen
            except TypeError:
                raise ConfigError(f"line {key_node.start_mark.line + 1}: a key must be a name") from None
            if duplicate:
                raise ConfigError(f"line {key_node.start_mark.line + 1}: duplicate key {_short(key)}")
            seen.add(key)
        return super().construct_mapping(node, deep=deep)


def _strict_load(text: str):
    loader = _StrictLoader(text)
    loader.depth = 0
    try:
        return loader.get_single_data()
    finally:
        loader.dispose()


def _yaml_error(err: yaml.YAMLError) -> str:
    """A YAML syntax error in one line, with the line and column where it was found.

    Examples:
        >>> try:
        ...     _strict_load("name: x\\ncacla:\\n  alpha_actor: [0.1\\nrbf: {}\\n")
        ... except yaml.YAMLError as err:
        ...     print(_yaml_error(err))
        not valid YAML at line 4, column 4: expected ',' or ']', but got ':' (while parsing a flow sequence that starts at line 3, column 16)
    """
    mark = getattr(err, "problem_mark", None)
    problem = getattr(err, "problem", None) or str(err).splitlines()[0]
    where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
    context, context_mark = getattr(err, "context", None), getattr(err, "context_mark", None)
    if context and context_mark is not None:
        context = f"{context} that starts at line {context_mark.line + 1}, column {context_mark.column + 1}"
    return f"not valid YAML{where}: {problem}" + (f" ({context})" if context else "")


def _read_yaml(path: Path) -> dict:
    try:
        raw = read_regular_file(path, MAX_FILE_BYTES)
    except ValueError as err:
        raise ConfigError(str(err)) from None  # it names the file
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ConfigError(f"{path}: not UTF-8 text (byte {err.start})") from None
    try:
        data = _strict_load(text)
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from None
    except yaml.YAMLError as err:
        raise ConfigError(f"{path}: {_yaml_error(err)}") from None
    except RecursionError:
        raise ConfigError(f"{path}: nested too deeply") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    return data


def _resolve_beside(system: str, path: Path) -> None:
    """Resolve (and so register) a config's system, its ``module:Class`` looked for in the config
    file's folder first, then in the current folder (see :func:`~safe_rl.systems.registry.resolve_system`)."""
    from safe_rl.systems.registry import resolve_system

    try:
        resolve_system(system, folders=(path.parent, ""))
    except ValueError as err:
        raise ValueError(f"system: {err}") from None


def load_experiment(path: str | Path) -> ExperimentConfig:
    """Load and validate one experiment file; errors name the key and the file.

    A ``system: "module:Class"`` is imported from the file's folder first, then from the
    current folder, then from ``sys.path`` (no ``PYTHONPATH`` needed for a module beside it).
    """
    path = Path(path)
    data = _read_yaml(path)
    try:
        cfg = _build(ExperimentConfig, data)
        _resolve_beside(cfg.system, path)
        cfg.validate()
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from None
    except (ValueError, TypeError) as err:
        raise ConfigError(f"{path}: {err}") from None
    return cfg


def load_suite(path: str | Path) -> tuple[SuiteConfig, list[ExperimentConfig]]:
    """Load a suite file and every experiment it names."""
    path = Path(path)
    data = _read_yaml(path)  # its errors name the file already
    try:
        suite = _build(SuiteConfig, data)
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from None
    if not suite.experiments:
        raise ConfigError(f"{path}: experiments must name at least one experiment file")
    return suite, [load_experiment(path.parent / name) for name in suite.experiments]


def is_suite(path: str | Path) -> bool:
    """Whether a YAML file is a suite (has an ``experiments`` list)."""
    data = _read_yaml(Path(path))
    return "experiments" in data
