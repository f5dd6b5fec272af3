"""Search files: a sweep file whose ``search:`` section has Ray Tune sample its points, loaded strictly.

A search file is YAML (paths relative to it)::

    base: ../cacla.yaml                 # one experiment file (not a suite, not a list)
    overrides: {runs: 2, trials: 30}    # optional: dotted keys set for every sample
    search:
      space:                            # what to sample: the distributions of ``random.space``
        rbf.width_scale: {loguniform: [0.5, 2.0]}
        cacla.actor_init: {uniform: [-1.0, 1.0]}
        gamma: {uniform: [0.8, 0.99]}
      metric: {window: 10}              # mean end-time (s) over each run's last 10 trials; lower is better
      samples: 8                        # configs Tune tries
      algorithm: optuna                 # optional: random (default) or optuna
      startup: 4                        # optional, optuna only: random samples before TPE models (default 10)
      scheduler: {asha: {grace_trials: 5, reduction_factor: 2}}   # optional: or none (default)
      seed: 0                           # optional: seed of the searcher (default 0)

``search:`` is exclusive with ``vary``, ``grid``, ``points`` and ``random``. Every key and value is
checked like the rest of a sweep file (one :class:`~safe_rl.training.config.ConfigError` naming
the file and the key): the space's keys are config keys (:func:`~safe_rl.sweeps.spec.check_value`,
the distributions of :func:`~safe_rl.sweeps.spec._distribution`), and the base experiment is
built and validated with both ends of every range and every choice before anything runs. Nothing
here imports Ray: the file is data; :mod:`safe_rl.sweeps.search` runs it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from safe_rl.sweeps.spec import _distribution, _mapping, check_search_alone, check_value, with_overrides
from safe_rl.training.config import ConfigError, ExperimentConfig, _read_yaml, _short, is_suite, load_experiment

#: the top-level keys of a search file
SEARCH_SECTIONS = ("base", "overrides", "search")
#: the keys of its ``search:`` section
SEARCH_KEYS = ("space", "metric", "samples", "algorithm", "startup", "scheduler", "seed")
#: Tune's searchers a file may name: ``random`` is Tune's ``BasicVariantGenerator``, ``optuna`` its
#: ``OptunaSearch`` (Optuna's TPE sampler)
ALGORITHMS = ("random", "optuna")
#: the most samples a search may ask for
MAX_SAMPLES = 10_000
#: Optuna's own default of random samples before TPE models the results
DEFAULT_STARTUP = 10
#: keys a search may not sample: ``trials`` is its unit of time (ASHA's ``max_t``)
NOT_SAMPLED = ("trials",)


@dataclass(frozen=True)
class Asha:
    """ASHA's settings (Tune's ``ASHAScheduler``, its time in training trials)."""

    grace_trials: int
    """Training trials every sample trains before it can be stopped (Tune's ``grace_period``)."""
    reduction_factor: float
    """At each rung only the best ``1 / reduction_factor`` of the samples go on."""


@dataclass
class SearchSpec:
    """A loaded search file: the base experiment (with the overrides), the space and the settings."""

    path: Path
    base: ExperimentConfig
    """The base experiment with the file's ``overrides`` (validated)."""
    overrides: dict[str, Any]
    space: dict[str, tuple[str, Any]]
    """Dotted key → ``(kind, arg)``: ``uniform``/``loguniform``/``randint`` with ``[low, high]``
    (``randint``: both ends included), or ``choice`` with its list of values."""
    window: int
    """The metric's trials: the mean end-time over the last ``window`` trials of every run."""
    samples: int
    algorithm: str
    startup: int
    """Optuna only: the random samples its TPE sampler draws before it models the results."""
    asha: Asha | None
    seed: int
    digest: str

    @property
    def trials(self) -> int:
        """Trials of every sample (the search's unit of time)."""
        return self.base.trials

    def values(self, sampled: dict[str, Any]) -> dict[str, Any]:
        """The config values of the sample Tune drew (``choice``: Tune draws the index), each
        checked by :func:`~safe_rl.sweeps.spec.check_value`; ``ConfigError`` for anything else.

        Examples:
            >>> spec = load_search("configs/sweeps/search_cacla.yaml")
            >>> spec.values({"rbf.width_scale": 1.5, "cacla.actor_init": 0.25, "gamma": 0.9})
            {'rbf.width_scale': 1.5, 'cacla.actor_init': 0.25, 'gamma': 0.9}
        """
        if set(sampled) != set(self.space):
            raise ConfigError(f"{self.path}: a sample must set {sorted(self.space)}, got {sorted(sampled)}")
        out = {}
        for dotted, (kind, arg) in self.space.items():
            value = sampled[dotted]
            if isinstance(value, np.generic):  # a numpy scalar from Tune's sampling
                value = value.item()
            if kind == "choice":
                if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value < len(arg):
                    raise ConfigError(f"{self.path}: search.space.{dotted}: choice index {_short(value)} "
                                      f"outside [0, {len(arg)})")
                value = arg[value]
            try:
                out[dotted] = check_value(dotted, value)
            except ConfigError as err:
                raise ConfigError(f"{self.path}: search.space.{err}") from None
        return out

    def config(self, values: dict[str, Any], name: str | None = None) -> ExperimentConfig:
        """The experiment of one sample: the base with ``values`` (from :meth:`values`) set,
        named ``name`` (default: the base's name), validated."""
        cfg = dataclasses.replace(with_overrides(self.base, values), name=name or self.base.name)
        try:
            cfg.validate()
        except ValueError as err:
            where = ", ".join(f"{k}={_short(v, 30)}" for k, v in values.items())
            raise ConfigError(f"{self.path}: sample ({where}): {err}") from None
        return cfg

    def manifest(self) -> dict:
        """What ``search.json`` holds: the file, its digest, the space and the settings."""
        return {"search": str(self.path), "digest": self.digest, "base": self.base.name,
                "space": {k: {kind: arg} for k, (kind, arg) in self.space.items()},
                "overrides": self.overrides, "window": self.window, "samples": self.samples,
                "algorithm": self.algorithm, "startup": self.startup if self.algorithm == "optuna" else None,
                "scheduler": None if self.asha is None else {"asha": dataclasses.asdict(self.asha)},
                "seed": self.seed, "trials": self.trials, "runs": self.base.runs}


def is_search(path: str | Path) -> bool:
    """Whether a sweep file has a ``search:`` section (it is then loaded by :func:`load_search`)."""
    return "search" in _read_yaml(Path(path))


def _integer(value: Any, key: str, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise ConfigError(f"{key}: expected an integer in [{low}, {high}], got {_short(value)}")
    return value


def _known(data: dict, known: tuple[str, ...], prefix: str) -> None:
    unknown = [k for k in data if k not in known]
    if unknown:
        raise ConfigError(f"unknown key {_short(prefix + str(unknown[0]))} (known: {', '.join(known)})")


def _base(data: dict, path: Path) -> ExperimentConfig:
    """The one base experiment, loaded (its errors name its own file)."""
    base = data.get("base")
    if isinstance(base, list):
        raise ConfigError(f"{path}: base: a search has one base experiment (its metric is that experiment's), "
                          "got a list; search each experiment in a file of its own")
    if not isinstance(base, str) or not base:
        raise ConfigError(f"{path}: base: name one experiment file (relative to the search file)")
    base_path = path.parent / base
    if not base_path.exists():  # anything else but a regular file is refused by name when read
        raise ConfigError(f"{path}: base: no such file {base_path}")
    if is_suite(base_path):
        raise ConfigError(f"{path}: base: {base_path} is a suite; a search has one base experiment (its metric "
                          "is that experiment's): name one of its experiment files")
    return load_experiment(base_path)


def _scheduler(value: Any, trials: int) -> Asha | None:
    if value is None or value == "none":
        return None
    if not isinstance(value, dict) or list(value) != ["asha"]:
        raise ConfigError(f"search.scheduler: expected none or {{asha: {{grace_trials: ..., reduction_factor: ...}}}}, "
                          f"got {_short(value)}")
    asha = _mapping(value["asha"], "search.scheduler.asha")
    _known(asha, ("grace_trials", "reduction_factor"), "search.scheduler.asha.")
    if "grace_trials" not in asha:
        raise ConfigError("search.scheduler.asha.grace_trials: missing (training trials before a sample can be "
                          "stopped)")
    grace = asha["grace_trials"]
    if isinstance(grace, bool) or not isinstance(grace, int) or not 1 <= grace < trials:
        raise ConfigError(f"search.scheduler.asha.grace_trials: expected an integer in [1, {trials - 1}] (below "
                          f"trials, {trials}, or ASHA stops nothing), got {_short(grace)}")
    factor = asha.get("reduction_factor", 2)
    if (isinstance(factor, bool) or not isinstance(factor, (int, float)) or not math.isfinite(factor)
            or not 1 < factor <= 100):
        raise ConfigError(f"search.scheduler.asha.reduction_factor: expected a number in (1, 100], got {_short(factor)}")
    return Asha(grace, float(factor))


def _space(data: Any, base: ExperimentConfig) -> dict[str, tuple[str, Any]]:
    space = _mapping(data, "search.space")
    if not space:
        raise ConfigError("search.space: name at least one key to sample")
    other = "sarsa." if base.algorithm == "cacla" else "cacla."
    dists = {}
    for dotted, spec in space.items():
        if dotted in NOT_SAMPLED:
            raise ConfigError(f"search.space.{dotted}: trials is the search's unit of time (ASHA's max_t); set it "
                              "in overrides")
        if isinstance(dotted, str) and dotted.startswith(other):
            raise ConfigError(f"search.space.{dotted}: the base experiment's algorithm is {base.algorithm}; "
                              f"{other}* keys change nothing")
        try:
            kind, arg = _distribution(dotted, spec, "search")
        except ConfigError as err:  # (a bound the key does not take is named by the key alone)
            raise ConfigError(str(err) if str(err).startswith("search.") else f"search.space.{dotted}: {err}") from None
        ends = arg if kind == "choice" else [int(a) if kind == "randint" else float(a) for a in arg]
        for value in ends:  # every value a sample can take at the ends of its range builds an experiment
            try:
                with_overrides(base, {dotted: check_value(dotted, value)}).validate()
            except ValueError as err:
                raise ConfigError(f"search.space.{dotted}: {_short(value, 30)}: {err}") from None
        dists[dotted] = (kind, arg)
    return dists


def load_search(path: str | Path) -> SearchSpec:
    """Load and check a search file (errors name the file and the key).

    Examples:
        >>> spec = load_search("configs/sweeps/search_cacla.yaml")
        >>> sorted(spec.space), spec.algorithm, spec.asha
        (['cacla.actor_init', 'gamma', 'rbf.width_scale'], 'optuna', Asha(grace_trials=5, reduction_factor=2.0))
    """
    path = Path(path)
    data = _read_yaml(path)
    try:
        check_search_alone(data)
        if "search" not in data:
            raise ConfigError("search: missing (a file without it lists points: safe_rl.sweeps.spec.load_sweep)")
        _known(data, SEARCH_SECTIONS, "")
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from None
    cfg = _base(data, path)
    try:
        overrides = {k: check_value(k, v) for k, v in _mapping(data.get("overrides", {}), "overrides").items()}
        base = with_overrides(cfg, overrides)
        try:
            base.validate()
        except ValueError as err:
            raise ConfigError(f"overrides: {err}") from None
        section = _mapping(data["search"], "search")
        _known(section, SEARCH_KEYS, "search.")
        for required in ("space", "metric", "samples"):
            if required not in section:
                raise ConfigError(f"search.{required}: missing")
        space = _space(section["space"], base)
        metric = _mapping(section["metric"], "search.metric")
        _known(metric, ("window",), "search.metric.")
        if "window" not in metric:
            raise ConfigError("search.metric.window: missing (the trials of every run the end-time is averaged over)")
        window = _integer(metric["window"], "search.metric.window", 1, base.trials)
        samples = _integer(section["samples"], "search.samples", 1, MAX_SAMPLES)
        algorithm = section.get("algorithm", "random")
        if algorithm not in ALGORITHMS:
            raise ConfigError(f"search.algorithm: expected one of {list(ALGORITHMS)}, got {_short(algorithm)}")
        if "startup" in section and algorithm != "optuna":
            raise ConfigError("search.startup: only algorithm optuna has a random startup")
        startup = _integer(section.get("startup", DEFAULT_STARTUP), "search.startup", 1, MAX_SAMPLES)
        asha = _scheduler(section.get("scheduler"), base.trials)
        seed = _integer(section.get("seed", 0), "search.seed", 0, 2**32 - 1)
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}") from None
    settings = {"base": dataclasses.asdict(base), "space": {k: [kind, arg] for k, (kind, arg) in space.items()},
                "window": window, "samples": samples, "algorithm": algorithm,
                "startup": startup if algorithm == "optuna" else None,
                "scheduler": None if asha is None else dataclasses.asdict(asha), "seed": seed}
    digest = hashlib.sha256(json.dumps(settings, sort_keys=True, default=str).encode()).hexdigest()[:16]
    return SearchSpec(path, base, overrides, space, window, samples, algorithm, startup, asha, seed, digest)
