"""The four testbeds of the paper's appendix by name, and any Gymnasium environment as ``gym:<id>``.

>>> from isps_ros.testbeds import TESTBEDS, make
>>> tb = make("cartpole")
>>> tb = make("gym:Pendulum-v1", gym_horizon=100)            # doctest: +SKIP

This package never imports rclpy.
"""
from __future__ import annotations

from importlib import import_module

from isps_ros.testbeds.base import Rollout, Testbed
from isps_ros.testbeds.gym import OPTION_NAMES as GYM_OPTIONS
from isps_ros.testbeds.gym import GymOptions, is_gym_name

_REGISTRY = {
    "lqr": ("isps_ros.testbeds.lqr", "LQRTestbed"),
    "cartpole": ("isps_ros.testbeds.cartpole", "CartpoleTestbed"),
    "mountain_car": ("isps_ros.testbeds.mountain_car", "MountainCarTestbed"),
    "acrobot": ("isps_ros.testbeds.acrobot", "AcrobotTestbed"),
}

#: Names of the registered testbeds, in the paper's order (``gym:<id>`` names come on top).
TESTBEDS: tuple[str, ...] = tuple(_REGISTRY)


def check_name(name) -> str:
    """``name`` if it is a testbed name (one of TESTBEDS or ``gym:<id>``), else ValueError."""
    if name in _REGISTRY or is_gym_name(name):
        return name
    raise ValueError(f"testbed {name!r} is unknown; choose one of {', '.join(TESTBEDS)}, or gym:<Gymnasium id> "
                     "(e.g. gym:Pendulum-v1)")


def testbed_options(name: str, values) -> dict:
    """The ``gym_*`` options of ``values`` (a dict or a config object) that ``make(name, ...)`` takes.

    For a paper testbed they must all be at their defaults (empty dict returned).

    Raises
    ------
    ValueError
        A ``gym_*`` option set for a paper testbed.
    """
    get = values.get if isinstance(values, dict) else (lambda k, d=None: getattr(values, k, d))
    defaults = GymOptions()
    given = {k: get(k, getattr(defaults, k)) for k in GYM_OPTIONS}
    if is_gym_name(name):
        return given
    changed = [k for k, v in given.items() if v != getattr(defaults, k)]
    if changed:
        raise ValueError(f"{', '.join(changed)}: only gym:<id> testbeds take gym_* options, not {name!r}")
    return {}


def make(name: str, **kwargs) -> Testbed:
    """A new testbed by name (keyword arguments go to its constructor; ``gym_*`` options for gym names).

    Raises
    ------
    ValueError
        For an unknown name (the message lists the valid names) or an environment that
        cannot be made.
    """
    if is_gym_name(name):
        from isps_ros.testbeds.gym import make_gym

        return make_gym(name, **kwargs)
    try:
        module, cls = _REGISTRY[name]
    except (KeyError, TypeError):
        raise ValueError(f"unknown testbed {name!r}; valid names: {', '.join(TESTBEDS)}, or gym:<Gymnasium id>") from None
    return getattr(import_module(module), cls)(**kwargs)


def return_upper_bound(name) -> float | None:
    """The upper bound on the return that testbed ``name`` declares (:attr:`Testbed.return_upper_bound`).

    None for a ``gym:<id>`` name, an unknown one or None (a robot's memory without a
    registered testbed): no bound is known.  Needs no testbed instance.
    """
    return _declared(name, "return_upper_bound")


def step_reward_lower_bound(name) -> float | None:
    """The lower bound on a step's reward that testbed ``name`` declares (:attr:`Testbed.step_reward_lower_bound`).

    None where none is known, as for :func:`return_upper_bound`.  Needs no testbed instance.
    """
    return _declared(name, "step_reward_lower_bound")


def _declared(name, attribute: str):
    """A class attribute of registered testbed ``name``, None for any other name."""
    if name not in _REGISTRY:
        return None
    module, cls = _REGISTRY[name]
    return getattr(getattr(import_module(module), cls), attribute)


__all__ = ["TESTBEDS", "GYM_OPTIONS", "GymOptions", "check_name", "is_gym_name", "make", "return_upper_bound",
           "step_reward_lower_bound",
           "testbed_options", "Testbed", "Rollout"]
