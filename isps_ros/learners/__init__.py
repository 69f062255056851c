"""Registry of learners: the paper's method, its ablations and the comparators.

Names are the paper's labels in lower case (Section 8): they are the CLI
``--algorithm`` values, the ROS ``algorithm`` parameter and the plot labels.
Each name is a learner class, its one configuration dataclass and the switches
that name sets on it; the ablations are switches of the one search, not copies.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from isps_ros.learners.base import Learner, Proposal
from isps_ros.learners.bo import BayesOptLearner, BOConfig
from isps_ros.learners.cmaes import CMAESConfig, CMAESLearner
from isps_ros.learners.gradient import (
    GPOMDPLearner,
    GradientConfig,
    ISGPOMDPLearner,
    ISGradientConfig,
    ReinforceLearner,
)
from isps_ros.learners.isps import ISPSConfig, TrustRegionISPSLearner
from isps_ros.learners.ours import ISPSLearner
from isps_ros.policies import Policy
from isps_ros.search import SearchConfig


@dataclass(frozen=True)
class AlgorithmSpec:
    """A registered algorithm: learner class, config class and the name's fixed switches."""

    name: str
    learner: type
    config: type
    switches: dict = field(default_factory=dict)
    description: str = ""


ALGORITHMS: dict[str, AlgorithmSpec] = {}


def register(spec: AlgorithmSpec) -> AlgorithmSpec:
    ALGORITHMS[spec.name] = spec
    return spec


def _search(name, description, **switches):
    register(AlgorithmSpec(name, ISPSLearner, SearchConfig, switches, description))


# The product's learner (isps_ros/learners/isps.py): first, so that it is the default everywhere.
register(AlgorithmSpec("isps", TrustRegionISPSLearner, ISPSConfig, {},
                       "the product's learner: ours on a lower confidence bound, natural steps in a self-calibrating KL trust region, GP steps where it stalls"))

# The estimate form is held fixed (weighted per-decision IS) across ours/ps variants so
# that each ablation changes exactly one of the paper's three components.
_search("ours", "the full method: memory + matrix baseline (MAT) + ESS region")
_search("ours-vec", "ours with the vector baseline on the trajectory estimate", estimate="trajectory")
_search("ours-rec", "ours with the recursive (tensor) baseline on the matrix baseline", baseline_depth=2)
_search("ours-b", "ours without an optimal baseline (GLO)", baseline_depth=0)
_search("ours-m", "ours without memory: search only from the last policy", memory=False)
_search("ours-e", "ours without the ESS search region", use_ess=False)
_search("ps", "Peshkin and Shelton: IS hill climbing, no memory, baseline or ESS", memory=False, baseline_depth=0, use_ess=False)
_search("ps+m", "PS plus memory", baseline_depth=0, use_ess=False)
_search("ps+b", "PS plus the matrix baseline", memory=False, use_ess=False)
_search("ps+e", "PS plus the ESS search region", memory=False, baseline_depth=0)

# Comparators (Section 8), each its own learner class and configuration.
register(AlgorithmSpec("gp", GPOMDPLearner, GradientConfig, {}, "GPOMDP with the optimal per-step baseline, fixed tuned step"))
register(AlgorithmSpec("isgp", ISGPOMDPLearner, ISGradientConfig, {}, "IS GPOMDP: GPOMDP from all past trials, mixture weights"))
register(AlgorithmSpec("reinforce", ReinforceLearner, GradientConfig, {}, "REINFORCE with the optimal baseline, fixed tuned step"))
register(AlgorithmSpec("cmaes", CMAESLearner, CMAESConfig, {}, "CMA-ES (pycma), one trial per candidate, one generation per M trials"))
register(AlgorithmSpec("bo", BayesOptLearner, BOConfig, {}, "Bayesian optimisation (scikit-optimize GP-EI), one evaluation per M-trial batch"))


def config_fields(name: str) -> dict[str, dataclasses.Field]:
    """The configuration fields of an algorithm (its ROS parameters and CLI flags)."""
    return {f.name: f for f in dataclasses.fields(spec_for(name).config)}


def spec_for(name: str) -> AlgorithmSpec:
    try:
        return ALGORITHMS[name]
    except KeyError:
        raise ValueError(f"unknown algorithm {name!r}; choose one of {', '.join(ALGORITHMS)}") from None


def make_config(name: str, **overrides):
    """The configuration of ``name``: its defaults, its switches, then ``overrides``.

    An override of a switch the name fixes is refused (``ours-e`` with ``use_ess=True``
    would not be ``ours-e``).
    """
    spec = spec_for(name)
    known = {f.name for f in dataclasses.fields(spec.config)}
    unknown = set(overrides) - known
    if unknown:
        raise ValueError(f"algorithm {name!r} has no option(s) {sorted(unknown)}")
    clash = {k for k in overrides if k in spec.switches and overrides[k] != spec.switches[k]}
    if clash:
        raise ValueError(f"algorithm {name!r} fixes {sorted(clash)}; choose another algorithm instead")
    return spec.config(**{**spec.switches, **overrides})


def make_learner(name: str, policy: Policy, rng: np.random.Generator, config=None, **overrides) -> Learner:
    """Build the learner ``name`` (with ``config``, or its defaults plus ``overrides``)."""
    spec = spec_for(name)
    if config is None:
        config = make_config(name, **overrides)
    return spec.learner(policy, config, rng)


__all__ = ["ALGORITHMS", "AlgorithmSpec", "Learner", "Proposal", "config_fields", "make_config", "make_learner", "register", "spec_for"]
