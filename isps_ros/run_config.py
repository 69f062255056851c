"""Run-level settings of one learning run, shared by the learner node and the CLI.

The learner's own hyperparameters live in its configuration dataclass (see
:mod:`isps_ros.learners`); this module holds everything else a run needs.  It
also turns any configuration dataclass into a table of named, typed, documented
options (:func:`options_of`), which the learner node declares as ROS parameters
and the CLI as flags, so both expose the same names with the same descriptions.

This module never imports rclpy.
"""
from __future__ import annotations

import dataclasses
import inspect
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from isps_ros.learners import ALGORITHMS
from isps_ros.testbeds import GymOptions, check_name, testbed_options


@dataclass
class RunConfig(GymOptions):
    """Run-level settings of a learning run (the learner's config holds the rest).

    The ``gym_*`` fields (:class:`~isps_ros.testbeds.gym.GymOptions`) configure a
    ``gym:<id>`` testbed and must stay at their defaults for the paper's testbeds.
    """

    #: testbed: lqr, cartpole, mountain_car, acrobot (the paper's appendix), or gym:<Gymnasium id>, e.g. gym:InvertedPendulum-v5
    testbed: str = "lqr"
    #: registered learner name (isps_ros.learners.ALGORITHMS): isps (the product's), ours (the paper's), ps, cmaes, bo, ...
    algorithm: str = "isps"
    #: iterations of the run in total, counting the initial policy's batch and any resumed from replay bags
    iterations: int = 10
    #: seed of the learner's random generator (np.random.default_rng(seed))
    seed: int = 0
    #: output MCAP file ('' = runs/<testbed>-<algorithm>-s<seed>-<time>.mcap)
    bag: str = ""
    #: bags loaded into the trial memory before the run starts (resume / warm start)
    replay: list = field(default_factory=list)
    #: index into the testbed's initial-policy pool (Section 7), used unless initial_theta is given
    initial_policy: int = 0
    #: initial policy parameters in the paper's parameterisation (empty = use initial_policy)
    initial_theta: list = field(default_factory=list)
    #: seconds without a trial for the current policy before it is re-requested (protocol.md)
    request_timeout: float = 10.0
    #: final-policy JSON path ('' = the bag path with .final.json instead of .mcap)
    final_json: str = ""
    #: after the last iteration, seconds without a trial before the learner stops taking late (in-flight) trials
    drain_timeout: float = 1.0
    #: largest serialized trial message accepted, in bytes (a longer one is refused as too_large unread)
    max_trial_bytes: int = 64 * 1024 * 1024
    #: repair cut-off replay bags in place before resuming (isps bag repair; the original is kept as <bag>.cut)
    repair_replay: bool = False
    #: group commit: seconds between fsyncs of the bag (0 = fsync every message); trials are acknowledged and policies published only after the fsync that makes them durable
    commit_interval: float = 0.0

    def __post_init__(self):
        check_name(self.testbed)
        self.gym_obs_scale = [float(v) for v in self.gym_obs_scale]
        self.gym_pool_low = [float(v) for v in self.gym_pool_low]
        self.gym_pool_high = [float(v) for v in self.gym_pool_high]
        self.testbed_options()  # ValueError for gym_* options on a paper testbed
        if self.algorithm not in ALGORITHMS:
            raise ValueError(f"algorithm {self.algorithm!r} is unknown; choose one of {', '.join(ALGORITHMS)}")
        for name in ("iterations", "seed", "initial_policy"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int):
                raise ValueError(f"{name} must be an integer, got {v!r}")
        if isinstance(self.gym_horizon, bool) or not isinstance(self.gym_horizon, int) or self.gym_horizon < 0:
            raise ValueError(f"gym_horizon must be an integer >= 0, got {self.gym_horizon!r}")
        if self.iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {self.iterations}")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")
        if not 0 <= self.initial_policy < 10:
            raise ValueError(f"initial_policy must index the 10-policy pool (0..9), got {self.initial_policy}")
        self.replay = [str(p) for p in self.replay if str(p)]
        self.initial_theta = [float(v) for v in self.initial_theta]
        if not all(math.isfinite(v) for v in self.initial_theta):
            raise ValueError(f"initial_theta must be finite, got {self.initial_theta}")
        if self.initial_theta:
            from isps_ros.testbeds import make

            names = make(self.testbed, **self.testbed_options()).policy.param_names
            if len(self.initial_theta) != len(names):
                raise ValueError(f"initial_theta for {self.testbed} needs {len(names)} values "
                                 f"({', '.join(names)}), got {len(self.initial_theta)}")
        self.request_timeout = float(self.request_timeout)
        if not (math.isfinite(self.request_timeout) and self.request_timeout > 0):
            raise ValueError(f"request_timeout must be a positive number of seconds, got {self.request_timeout!r}")
        self.drain_timeout = float(self.drain_timeout)
        if not (math.isfinite(self.drain_timeout) and 0 <= self.drain_timeout <= 3600):
            raise ValueError(f"drain_timeout must be 0..3600 seconds, got {self.drain_timeout!r}")
        self.commit_interval = float(self.commit_interval)
        if not (math.isfinite(self.commit_interval) and 0 <= self.commit_interval <= 10):
            raise ValueError(f"commit_interval must be 0..10 seconds, got {self.commit_interval!r}")
        if isinstance(self.max_trial_bytes, bool) or not isinstance(self.max_trial_bytes, int) \
                or not 1024 <= self.max_trial_bytes <= 2**31:
            raise ValueError(f"max_trial_bytes must be an integer in 1024..2**31, got {self.max_trial_bytes!r}")
        if self.bag and not str(self.bag).endswith(".mcap"):
            raise ValueError(f"bag must be an .mcap path, got {self.bag!r}")
        if self.bag and any(Path(self.bag).resolve() == Path(p).resolve() for p in self.replay):
            raise ValueError(f"bag {self.bag!r} is also a replay bag; record the resumed run to a new file")

    def testbed_options(self) -> dict:
        """The keyword arguments of ``testbeds.make(self.testbed, ...)`` (the gym_* options of a gym testbed)."""
        return testbed_options(self.testbed, self)

    def resolved_bag(self, stamp: str) -> Path:
        """The output bag path (``bag``, or the default name under ``runs/`` with ``stamp``)."""
        if self.bag:
            return Path(self.bag)
        return Path("runs") / f"{self.testbed.replace(':', '_')}-{self.algorithm}-s{self.seed}-{stamp}.mcap"

    def resolved_final_json(self, bag_path: Path) -> Path:
        """Where the final policy goes: ``final_json`` or ``<bag without .mcap>.final.json``."""
        if self.final_json:
            return Path(self.final_json)
        return bag_path.with_suffix(".final.json")


@dataclass(frozen=True)
class Option:
    """One option of a configuration dataclass: a ROS parameter and a CLI flag.

    Attributes
    ----------
    name : str
    kind : type
        ``bool``, ``int``, ``float``, ``str`` or ``list`` (of str or float, by ``item``).
    default : Any
    doc : str
        The ``#:`` comment above the field.
    item : type or None
        Element type of a list option.
    """

    name: str
    kind: type
    default: Any
    doc: str
    item: type | None = None


_LIST_ITEMS = {"replay": str, "initial_theta": float, "gym_obs_scale": float, "gym_pool_low": float,
               "gym_pool_high": float}


def field_docs(cls) -> dict[str, str]:
    """The ``#:`` comment above each field of a dataclass (base classes included)."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            lines = inspect.getsource(klass).splitlines()
        except (OSError, TypeError):
            continue
        pending: list[str] = []
        for line in lines:
            s = line.strip()
            if s.startswith("#:"):
                pending.append(s[2:].strip())
                continue
            m = re.match(r"^([A-Za-z_][A-Za-z0-9_]*)\s*:", s)
            if m and pending:
                docs[m.group(1)] = " ".join(pending)
            pending = []
    return docs


def options_of(cls) -> list[Option]:
    """Every field of a configuration dataclass as an :class:`Option`, in declaration order."""
    docs = field_docs(cls)
    out = []
    for f in dataclasses.fields(cls):
        if f.default is not dataclasses.MISSING:
            default = f.default
        elif f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
            default = f.default_factory()  # type: ignore[misc]
        else:
            raise ValueError(f"{cls.__name__}.{f.name} has no default; every option needs one")
        kind = type(default)
        if kind not in (bool, int, float, str, list):
            raise ValueError(f"{cls.__name__}.{f.name}: options must be bool, int, float, str or list, got {kind}")
        item = _LIST_ITEMS.get(f.name, str) if kind is list else None
        out.append(Option(f.name, kind, default, docs.get(f.name, f.name), item))
    return out


def coerce(option: Option, value: Any) -> Any:
    """Check ``value`` has ``option``'s type (an int is accepted for a float); return it converted.

    Raises
    ------
    ValueError
        With a one-line reason.
    """
    k = option.kind
    if k is bool:
        if isinstance(value, bool):
            return value
    elif k is int:
        if isinstance(value, int) and not isinstance(value, bool):
            return value
    elif k is float:
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return float(value)
    elif k is str:
        if isinstance(value, str):
            return value
    elif k is list:
        if isinstance(value, (list, tuple)) or (hasattr(value, "tolist") and not isinstance(value, str)):
            items = list(value.tolist() if hasattr(value, "tolist") else value)
            if isinstance(value, (bytes, bytearray)) and not items:
                return []
            if option.item is float and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in items):
                return [float(v) for v in items]
            if option.item is str and all(isinstance(v, str) for v in items):
                return items
            if not items:
                return []
        raise ValueError(f"{option.name} must be a list of {option.item.__name__}, got {value!r}")
    raise ValueError(f"{option.name} must be {k.__name__}, got {value!r} ({type(value).__name__})")


def run_options() -> list[Option]:
    """The :class:`RunConfig` options."""
    return options_of(RunConfig)


__all__ = ["RunConfig", "Option", "field_docs", "options_of", "coerce", "run_options"]
