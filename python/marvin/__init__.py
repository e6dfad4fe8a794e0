"""marvin: fleet routing for mapping vehicles (MARVIN, ICML 2020) from Python.

The environments are the episodes of ``marvin eval``, stepped one decision at a time in Rust:

- :func:`env` — a PettingZoo ``AECEnv`` (one vehicle decides per step: the one that reached its
  target, the working vehicle with the lowest clock).
- :func:`parallel_env` — a PettingZoo ``ParallelEnv`` over the same episodes.
- :func:`policy` — a method ``marvin eval`` knows (``greedy``, ``replan``, ``marvin-rl``, ...) with
  ``act(observation) -> action``.
- :func:`evaluate` — episodes driven from Python, costs per method.
- :class:`VecEnv` — many episodes stepped together in Rust with the GIL released.
- :func:`run_scenario` — a scenario file run as ``marvin run`` runs it (SUMO in this process, or
  the built-in models), with a method or a Python policy; returns the summary.

See docs/python.md for the observation columns and how the hidden draws match ``marvin eval``.
"""

from ._marvin import (
    EpisodeFinishedError,
    InvalidActionError,
    MarvinError,
    RunAbortedError,
    feature_names,
    methods,
)
from .env import MarvinAEC, MarvinParallel, Observation, env, parallel_env
from .policy import Policy, evaluate, policy
from .run import run_scenario
from .vec import VecEnv

FEATURE_NAMES = tuple(feature_names())
"""Names of the node feature columns of an observation's ``features``, in order."""

METHODS = tuple(methods())
"""The method names :func:`policy` accepts (the baselines, then the learned methods)."""

__all__ = [
    "EpisodeFinishedError",
    "FEATURE_NAMES",
    "InvalidActionError",
    "METHODS",
    "MarvinAEC",
    "MarvinError",
    "MarvinParallel",
    "Observation",
    "Policy",
    "RunAbortedError",
    "VecEnv",
    "env",
    "evaluate",
    "parallel_env",
    "policy",
    "run_scenario",
]
