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


class ConfigError(ValueError):
    """A config file is malformed; the message names the file and the key."""


#: the loosest dopri5 tolerances training accepts. Measured with the native dopri5: rtol 1e-3 /
#: atol 1e-6 (MATLAB's defaults) flagged 2-5 % of all steps as violations (L rising by
#: integration error past the audit's 5e-5; SARSA 4 and CACLA, 20 runs × 100 trials: 8 419 and
#: 5 376 of about 200 000), rtol 1e-4 / atol 1e-7 about half as many, rtol 1e-5 / atol 1e-8 none
#: in those runs but 11 in the full Table 1 (12.5 million lane-steps; SARSA 1 and 2), and
#: rtol 1e-6 / atol 1e-9 none in the full Table 1
TRAINING_TOLERANCES = {"rtol": 1e-6, "atol": 1e-9}


@dataclass
class SarsaConfig:
    """SARSA (paper Section 3.3)."""

    alpha: float = 0.3  # learning rate α of eq. 3
    epsilon_start: float = 0.1  # ε-greedy exploration at trial 1 ...
    epsilon_end: float = 0.0  # ... linearly to this at the last trial
    values: list[float] = field(default_factory=lambda: [0.5, 1.0])  # the two w, in units of system.param_unit
    tie_break: Literal["random", "first"] = "random"  # greedy ties (all of Q starts equal): random or lowest index
    q_init: float = 0.0  # initial Q of every action, as the mean over the feature box (equal weights)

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

    alpha_critic: float = 0.3  # α_V of eq. 6
    alpha_actor: float = 0.1  # α_π of eq. 9
    sigma_start: float = 0.225  # Gaussian exploration σ (eq. 8) at trial 0 ...
    sigma_end: float = 0.0  # ... linearly to this at the last trial
    actor_init: float = 0.5  # initial actor output, in units of system.param_unit (the paper is silent)
    actor_target: Literal["applied", "sent"] = "applied"  # learn toward the w applied, or the raw sample

    def validate(self) -> None:
        _check(0 < self.alpha_critic <= 1, "alpha_critic", "must lie in (0, 1]")
        _check(0 < self.alpha_actor <= 1, "alpha_actor", "must lie in (0, 1]")
        _check(0 <= self.sigma_end <= self.sigma_start, "sigma_start", "and sigma_end must satisfy 0 <= end <= start")
        _check(math.isfinite(self.actor_init), "actor_init", "must be finite")
        _check(self.actor_target in ("applied", "sent"), "actor_target", "must be 'applied' or 'sent'")


@dataclass
class RBFConfig:
    """The grid of Gaussian units (paper eq. 17–18, Section 3.3)."""

    centers: list[int] = field(default_factory=lambda: [34, 31])  # units per state dimension (1054)
    width_scale: float = 1.0  # σ_j = (width_scale · spacing_j)², see REPRODUCTION.md
    normalize: bool = False  # divide activations by their sum
    periodic_offset: float = 0.0  # first centre of an angle at low + offset·spacing (0.5: between grid points)

    def validate(self) -> None:
        _check(len(self.centers) >= 1 and all(isinstance(c, int) and c >= 1 for c in self.centers), "centers",
               "must be a list of positive integers")
        _check(0 < self.width_scale <= 100, "width_scale", "must lie in (0, 100]")
        _check(0 <= self.periodic_offset < 1, "periodic_offset", "must lie in [0, 1)")


@dataclass
class ExperimentConfig:
    """One experiment of Table 1: an algorithm, its hyperparameters, ``runs`` independent lanes."""

    name: str = "experiment"
    algorithm: Literal["sarsa", "cacla"] = "cacla"
    system: str = "pendulum"  # a registered name, "package.module:ClassName", or a safe_rl.systems entry point
    system_params: dict[str, Any] = field(default_factory=dict)  # overrides of the system's constructor
    runs: int = 20  # independent runs, trained as lanes of one batched env
    trials: int = 1000  # trials per run; the last one is greedy
    gamma: float = 0.5  # discount γ
    seed: int = 0
    paper_end_time: float | None = None  # the paper's Table 1 value, for the report
    checkpoint_every: int = 50  # trials (of the slowest lane) between checkpoints
    #: run each training step under torch.compile (the first step of each lane count compiles,
    #: about 20 s cold, a few seconds from the cache): one graph with a native interval, two
    #: around a torch interval; the numbers are those of the eager step up to rounding
    compile: bool = False
    integrator: IntegratorConfig = field(
        default_factory=lambda: IntegratorConfig(method="rk4", compile=True, native=True))
    rbf: RBFConfig = field(default_factory=RBFConfig)
    sarsa: SarsaConfig = field(default_factory=SarsaConfig)
    cacla: CaclaConfig = field(default_factory=CaclaConfig)

    def validate(self) -> None:
        _check(isinstance(self.name, str) and NAME_PATTERN.fullmatch(self.name) is not None, "name",
               f"must be 1-{MAX_NAME} letters, digits, '.', '_' or '-', not starting with '.' "
               "(it names the run's folder)")
        _check(self.algorithm in ("sarsa", "cacla"), "algorithm", "must be 'sarsa' or 'cacla'")
        _check(1 <= self.runs <= MAX_RUNS, "runs", f"must lie in [1, {MAX_RUNS}]")
        _check(2 <= self.trials <= MAX_TRIALS, "trials", f"must lie in [2, {MAX_TRIALS}]")
        _check(0 <= self.gamma <= 1, "gamma", "must lie in [0, 1]")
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
        if self.integrator.method == "dopri5":
            for key, loosest in TRAINING_TOLERANCES.items():
                _check(getattr(self.integrator, key) <= loosest, f"integrator.{key}",
                       f"must be <= {loosest:g} for training: looser tolerances let integration error raise L "
                       "past the audit's tolerance (flagged as violations)")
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
    experiments: list[str] = field(default_factory=list)
    baselines: list[float] = field(default_factory=lambda: [1.0, 0.5])  # constant-w rows, units of param_unit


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
        raise ConfigError(f"{path}: not valid YAML ({str(err).splitlines()[0]})") from None
    except RecursionError:
        raise ConfigError(f"{path}: nested too deeply") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping at the top level")
    return data


def load_experiment(path: str | Path) -> ExperimentConfig:
    """Load and validate one experiment file; errors name the key and the file."""
    path = Path(path)
    data = _read_yaml(path)
    try:
        cfg = _build(ExperimentConfig, data)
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
