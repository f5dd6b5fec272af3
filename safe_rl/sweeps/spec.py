"""Sweep files: a base experiment (or suite) and the points to train, loaded strictly.

A sweep file is YAML::

    base: ../cacla.yaml            # an experiment or suite file (every experiment in it), or a list of them
    overrides:                     # optional: dotted keys set for every point
      trials: 300
    vary:                          # optional: one key at a time, the others at the base
      rbf.width_scale: [0.5, 2.0]
      cacla.actor_init: [1.0]
    grid:                          # optional: every combination
      gamma: [0.5, 0.9]
      seed: [0, 1]
    points:                        # optional: explicit points, each a mapping of dotted keys
      - {integrator.method: dopri5, integrator.rtol: 1.0e-7, integrator.atol: 1.0e-10}
    random:                        # optional: samples drawn with their own seed
      samples: 4
      seed: 0
      space:
        cacla.alpha_actor: {uniform: [0.05, 0.3]}
        cacla.alpha_critic: {loguniform: [0.05, 0.5]}
        rbf.normalize: {choice: [true, false]}
        rbf.centers: {choice: [[34, 31], [17, 16]]}

Paths are relative to the sweep file. A key is any config field by dotted path
(``rbf.width_scale``, ``sarsa.tie_break``, ``integrator.rtol``, ``system_params.taper``, ...);
its value is checked like the same key in an experiment file. The points are the base (when
``vary`` is given, or when nothing is swept), each ``vary`` value, each ``grid`` combination,
each of ``points`` and each ``random`` sample, without duplicates, in that order; every point
is trained for every base experiment, except where it sets only the other algorithm's keys
(``cacla.*`` for a SARSA experiment, ``sarsa.*`` for a CACLA one): that point is the base
point there, which is trained once. Any error names the file and the key (:class:`~safe_rl.training.config.ConfigError`).

A file may instead have a ``search:`` section, exclusive with ``vary``, ``grid``, ``points`` and
``random``: Ray Tune then samples the points (:mod:`safe_rl.sweeps.search_spec`,
:mod:`safe_rl.sweeps.search`); :func:`load_sweep` refuses it.
"""

from __future__ import annotations

import copy
import dataclasses
import hashlib
import itertools
import json
import math
import random
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from safe_rl.training.config import (ConfigError, ExperimentConfig, _coerce, _read_yaml, _short, is_suite,
                                     load_experiment, load_suite)

#: the most points a sweep may have (over all base experiments)
MAX_POINTS = 10_000
SECTIONS = ("base", "overrides", "vary", "grid", "points", "random")
#: the sections that list points; a ``search:`` section (:mod:`safe_rl.sweeps.search_spec`) replaces them
POINT_SECTIONS = ("vary", "grid", "points", "random")
DISTRIBUTIONS = ("uniform", "loguniform", "randint", "choice")
#: keys a sweep may not set: the points' names are the sweep's
FIXED = ("name",)


@dataclass
class SweepPoint:
    """One experiment of a sweep: its name, the base it came from and its dotted overrides."""

    name: str
    base: str
    overrides: dict[str, Any]
    config: ExperimentConfig
    index: int  # the point's number in the file (the same for every base experiment)


@dataclass
class Sweep:
    """A loaded sweep: the points, the swept keys and a digest of everything that defines them."""

    path: Path
    points: list[SweepPoint]
    swept: list[str]  # keys of vary, grid and random, in file order
    digest: str
    #: ``"<base>-p<i>"`` of a point not trained for that base (it set only the other algorithm's
    #: keys) → the point that stands in for it
    same_as: dict[str, str] = dataclasses.field(default_factory=dict)
    indices: int = 0  # points per base in the file (before leaving any out)


# ---- dotted keys -----------------------------------------------------------------------------------
def _field_type(cfg_cls, dotted: str):
    """The annotation of ``dotted`` in ``cfg_cls``; ``ConfigError`` for an unknown key."""
    kind, parts = cfg_cls, dotted.split(".")
    for i, part in enumerate(parts):
        prefix = ".".join(parts[:i])
        if typing.get_origin(kind) is dict:  # system_params.<name>: any name, checked by the system
            if i != len(parts) - 1:
                raise ConfigError(f"{dotted}: {prefix} takes names, not nested keys")
            return Any
        if not dataclasses.is_dataclass(kind):
            raise ConfigError(f"{dotted}: {prefix} has no keys")
        hints = typing.get_type_hints(kind)
        if part not in hints:
            raise ConfigError(f"unknown key {_short(dotted)} (known under {prefix or 'the top level'}: "
                              f"{', '.join(sorted(hints))})")
        kind = hints[part]
    if dataclasses.is_dataclass(kind) or typing.get_origin(kind) is dict:
        raise ConfigError(f"{dotted}: a whole section cannot be swept; sweep its keys (e.g. {dotted}.<key>)")
    return kind


def check_value(dotted: str, value: Any) -> Any:
    """``value`` as the config key ``dotted`` takes it (type-checked), or ``ConfigError``."""
    if not isinstance(dotted, str) or not dotted:
        raise ConfigError(f"a key must be a dotted name, got {_short(dotted)}")
    if dotted.split(".")[0] in FIXED:
        raise ConfigError(f"{dotted}: a sweep names its points itself")
    kind = _field_type(ExperimentConfig, dotted)
    if kind is Any:
        if isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(f"{dotted}: expected a finite number, got {value!r}")
        if not isinstance(value, (bool, int, float, str)):
            raise ConfigError(f"{dotted}: expected a number, a flag or a name, got {type(value).__name__}")
        return value
    return _coerce(value, kind, dotted)


def with_overrides(cfg: ExperimentConfig, overrides: dict[str, Any]) -> ExperimentConfig:
    """A copy of ``cfg`` with every ``dotted: value`` set (values already checked)."""
    out = copy.deepcopy(cfg)
    for dotted, value in overrides.items():
        *path, last = dotted.split(".")
        obj: Any = out
        for part in path:
            obj = getattr(obj, part)
        if isinstance(obj, dict):
            obj[last] = value
        else:
            setattr(obj, last, value)
    return out


def get_value(cfg: ExperimentConfig, dotted: str) -> Any:
    """The value of ``dotted`` in ``cfg`` (``None`` for a system parameter left at its default)."""
    obj: Any = cfg
    for part in dotted.split("."):
        obj = obj.get(part) if isinstance(obj, dict) else getattr(obj, part)
    return obj


# ---- the file --------------------------------------------------------------------------------------
def _mapping(data: Any, key: str) -> dict:
    if not isinstance(data, dict):
        raise ConfigError(f"{key}: expected a mapping of dotted keys, got {type(data).__name__}")
    return data


def _value_list(values: Any, key: str) -> list:
    if not isinstance(values, list) or not values:
        raise ConfigError(f"{key}: expected a non-empty list of values, got {_short(values)}")
    if len(values) > MAX_POINTS:
        raise ConfigError(f"{key}: more than {MAX_POINTS:,} values")
    return [check_value(key.split(".", 1)[1], v) for v in values]


def _distribution(dotted: str, spec: Any, section: str = "random") -> tuple[str, Any]:
    """``(kind, arg)`` of the distribution ``spec`` of the key ``dotted`` in ``<section>.space``
    (``random`` or ``search``), checked: both ends of a range, and every choice, are values the key
    takes; ``ConfigError`` naming ``<section>.space.<dotted>`` otherwise."""
    key = f"{section}.space.{dotted}"
    if not isinstance(spec, dict) or len(spec) != 1 or next(iter(spec)) not in DISTRIBUTIONS:
        raise ConfigError(f"{key}: expected one of {{{': ..., '.join(DISTRIBUTIONS)}: ...}}, got {_short(spec)}")
    (kind, arg), = spec.items()
    if kind == "choice":
        return kind, _value_list(arg, f"{section}.{dotted}")
    if (not isinstance(arg, list) or len(arg) != 2
            or not all(isinstance(a, (int, float)) and not isinstance(a, bool) and math.isfinite(a) for a in arg)
            or not arg[0] < arg[1]):
        raise ConfigError(f"{key}.{kind}: expected [low, high] with finite low < high, got {_short(arg)}")
    if kind == "loguniform" and arg[0] <= 0:
        raise ConfigError(f"{key}.loguniform: low must be > 0, got {arg[0]}")
    if kind == "randint" and not all(isinstance(a, int) for a in arg):
        raise ConfigError(f"{key}.randint: expected integers [low, high], got {_short(arg)}")
    for bound in arg:  # both ends must be values the key takes
        check_value(dotted, int(bound) if kind == "randint" else float(bound))
    return kind, arg


def check_search_alone(data: dict) -> None:
    """``ConfigError`` if a sweep file's mapping ``data`` has a ``search:`` section beside one that
    lists points (``vary``, ``grid``, ``points``, ``random``): a file either lists its points or
    searches for them.

    Examples:
        >>> check_search_alone({"base": "cacla.yaml", "search": {}, "vary": {}})
        Traceback (most recent call last):
        ...
        safe_rl.training.config.ConfigError: search: cannot be combined with vary (a sweep file either lists its points or searches; give them as two files)
    """
    if "search" in data:
        listed = [k for k in POINT_SECTIONS if k in data]
        if listed:
            raise ConfigError(f"search: cannot be combined with {', '.join(listed)} (a sweep file either lists its "
                              "points or searches; give them as two files)")


def _draw(rng: random.Random, kind: str, arg: Any) -> Any:
    if kind == "choice":
        return arg[rng.randrange(len(arg))]
    if kind == "uniform":
        return rng.uniform(*arg)
    if kind == "loguniform":
        return math.exp(rng.uniform(math.log(arg[0]), math.log(arg[1])))
    return rng.randint(*arg)  # randint: both ends included


def _point_sets(data: dict) -> tuple[list[dict], list[str]]:
    """The override dicts of every point (before the base experiments), and the swept keys."""
    points: list[dict] = []
    swept: list[str] = []
    vary = _mapping(data.get("vary", {}), "vary")
    grid = _mapping(data.get("grid", {}), "grid")
    rand = data.get("random")
    explicit = data.get("points", [])
    if not isinstance(explicit, list):
        raise ConfigError(f"points: expected a list of mappings of dotted keys, got {type(explicit).__name__}")
    if len(explicit) > MAX_POINTS:
        raise ConfigError(f"points: more than {MAX_POINTS:,} points")
    if vary or not (grid or rand or explicit):
        points.append({})
    for dotted, values in vary.items():
        swept.append(dotted)
        points += [{dotted: v} for v in _value_list(values, f"vary.{dotted}")]
    if grid:
        keys = list(grid)
        swept += [k for k in keys if k not in swept]
        lists = [_value_list(grid[k], f"grid.{k}") for k in keys]
        if math.prod(len(v) for v in lists) > MAX_POINTS:
            raise ConfigError(f"grid: more than {MAX_POINTS:,} combinations")
        points += [dict(zip(keys, combo)) for combo in itertools.product(*lists)]
    for i, point in enumerate(explicit):
        point = _mapping(point, f"points[{i}]")
        swept += [k for k in point if k not in swept]
        points.append({k: check_value(k, v) for k, v in point.items()})
    if rand is not None:
        rand = _mapping(rand, "random")
        unknown = set(rand) - {"samples", "seed", "space"}
        if unknown:
            raise ConfigError(f"unknown key random.{sorted(unknown)[0]} (known: samples, seed, space)")
        samples, seed = rand.get("samples"), rand.get("seed", 0)
        if isinstance(samples, bool) or not isinstance(samples, int) or not 1 <= samples <= MAX_POINTS:
            raise ConfigError(f"random.samples: expected an integer in [1, {MAX_POINTS}], got {_short(samples)}")
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ConfigError(f"random.seed: expected an integer >= 0, got {_short(seed)}")
        space = _mapping(rand.get("space"), "random.space")
        if not space:
            raise ConfigError("random.space: name at least one key to sample")
        dists = {k: _distribution(k, v) for k, v in space.items()}
        swept += [k for k in dists if k not in swept]
        rng = random.Random(seed)
        for _ in range(samples):
            points.append({k: check_value(k, _draw(rng, kind, arg)) for k, (kind, arg) in dists.items()})
    unique: list[dict] = []
    for p in points:
        if p not in unique:
            unique.append(p)
    return unique, swept


def load_sweep(path: str | Path) -> Sweep:
    """Load and check a sweep file, and every point's config (errors name the file and key).

    Examples:
        >>> import tempfile, pathlib
        >>> folder = pathlib.Path(tempfile.mkdtemp())
        >>> _ = (folder / "sweep.yaml").write_text(
        ...     "base: " + str(pathlib.Path("configs/cacla.yaml").resolve()) + "\\n"
        ...     "overrides: {runs: 2, trials: 3}\\n"
        ...     "vary: {rbf.width_scale: [0.5, 2.0]}\\n")
        >>> [(p.name, p.overrides) for p in load_sweep(folder / "sweep.yaml").points]
        [('cacla-p000', {}), ('cacla-p001', {'rbf.width_scale': 0.5}), ('cacla-p002', {'rbf.width_scale': 2.0})]
    """
    path = Path(path)
    data = _read_yaml(path)
    try:
        check_search_alone(data)
        if "search" in data:
            raise ConfigError("search: this file searches with Ray Tune; `safe-rl sweep` runs it "
                              "(safe_rl.sweeps.search.run_search), load_sweep lists points only")
        unknown = [k for k in data if k not in SECTIONS]
        if unknown:
            raise ConfigError(f"unknown key {_short(unknown[0])} (known: {', '.join(SECTIONS)})")
        base = data.get("base")
        bases_named = base if isinstance(base, list) else [base]
        if not bases_named or not all(isinstance(b, str) and b for b in bases_named):
            raise ConfigError("base: name an experiment or suite file, or a list of them (relative to the sweep file)")
        fixed = {k: check_value(k, v) for k, v in _mapping(data.get("overrides", {}), "overrides").items()}
        sets, swept = _point_sets(data)
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from None
    bases = []
    for name in bases_named:
        base_path = path.parent / name
        if not base_path.exists():  # anything else but a regular file is refused by name when read
            raise ConfigError(f"{path}: base: no such file {base_path}")
        bases += load_suite(base_path)[1] if is_suite(base_path) else [load_experiment(base_path)]
    names = [b.name for b in bases]
    if len(set(names)) != len(names):
        raise ConfigError(f"{path}: base: experiment names must be distinct, got {names}")
    if len(sets) * len(bases) > MAX_POINTS:
        raise ConfigError(f"{path}: {len(sets)} points x {len(bases)} experiments exceed {MAX_POINTS:,}")
    points, same_as = [], {}
    for cfg in bases:
        seen: dict[str, str] = {}  # overrides (as JSON) → point name
        for i, overrides in enumerate(sets):
            other = "sarsa." if cfg.algorithm == "cacla" else "cacla."
            overrides = {k: v for k, v in overrides.items() if not k.startswith(other)}
            name = f"{cfg.name}-p{i:03d}"
            key = json.dumps(overrides, sort_keys=True, default=str)
            if key in seen:  # the same experiment as an earlier point of this base
                same_as[name] = seen[key]
                continue
            seen[key] = name
            merged = {**fixed, **overrides}
            point_cfg = dataclasses.replace(with_overrides(cfg, merged), name=name)
            try:
                point_cfg.validate()
            except ValueError as err:
                where = ", ".join(f"{k}={_short(v, 30)}" for k, v in overrides.items()) or "the base"
                raise ConfigError(f"{path}: point {name} ({where}): {err}") from None
            points.append(SweepPoint(name, cfg.name, overrides, point_cfg, i))
    digest = hashlib.sha256(json.dumps([dataclasses.asdict(p.config) for p in points], sort_keys=True,
                                       default=str).encode()).hexdigest()[:16]
    return Sweep(path, points, swept, digest, same_as, len(sets))
