"""Whole scenario runs from Python: :func:`run_scenario` runs a scenario file as ``marvin run``
does, into the same result folder, with the policy a :func:`marvin.policy` method or your own
Python object, under SUMO (in this process) or the built-in traffic models."""

from __future__ import annotations

import json

import numpy as np

from . import _marvin
from .env import Observation
from .policy import Policy


class _Decider:
    """Builds, for each decision the run asks of a Python policy, the observation dict the
    package's environments give (``features``, ``distance``, ``adjacency``, ``position``,
    ``action_mask``) and asks the policy for the action."""

    def __init__(self, policy):
        if hasattr(policy, "act"):
            self._act = policy.act
        elif callable(policy):
            self._act = policy
        else:
            raise TypeError(
                "policy= takes a marvin.policy(NAME), a method name, a callable "
                "observation -> action, or an object with act(observation); "
                f"not {type(policy).__name__}"
            )
        self.n = 0

    def reset(self, n, agents, features, distance, adjacency):
        self.n, self.agents, self.features = n, agents, features
        self._distance = np.frombuffer(distance, np.float32).reshape(n, n)
        self._adjacency = np.frombuffer(adjacency, np.int8).reshape(n, n)

    def decide(self, agent, position, decisions, features, mask):
        n = self.n
        obs = Observation(
            features=np.frombuffer(features, np.float32).reshape(n, self.features),
            distance=self._distance,
            adjacency=self._adjacency,
            position=int(position),
            action_mask=np.frombuffer(mask, np.int8),
        )
        # No episode object stands behind a run's observation: a marvin.policy is run in Rust.
        obs.episode, obs.agent, obs.decisions = None, int(agent), int(decisions)
        action = self._act(obs)
        if action is None:
            return None
        try:
            return int(action)
        except (TypeError, ValueError):
            raise TypeError(
                f"the policy returned {action!r}: an action is an integer (a segment, or n to retire)"
            ) from None


def _policy_name(policy):
    name = getattr(policy, "name", None)
    if isinstance(name, str) and name:
        return name
    name = getattr(policy, "__name__", None)
    if isinstance(name, str) and name and name != "<lambda>":
        return name
    return "python"


def run_scenario(scenario, policy=None, traffic=None, out=None, seed=None, venv=None):
    """Runs scenario file ``scenario`` as ``marvin run SCENARIO`` does and returns its summary
    (the result folder's ``summary.json``) as a dict.

    - ``policy``: ``None`` (the scenario's ``[policy]``), a method name or a
      :func:`marvin.policy` (run in Rust, as ``marvin run --policy NAME`` runs it), or your own:
      a callable ``observation -> action`` or an object with ``act(observation)``, asked for the
      next target of each vehicle that reached its target, on the observation dict of
      :func:`marvin.env` (``obs.agent`` is the vehicle; ``obs.episode`` is ``None``).
    - ``traffic``: ``"sumo"``, ``"macro"`` or ``"none"`` (default: the scenario's). SUMO runs in
      this process, one run at a time (libsumo holds one simulation per process).
    - ``out``: the result folder (default: the scenario's ``output.dir``, else ``runs/<name>``);
      pictures are not drawn from Python (``marvin run`` draws them).
    - ``seed``: overrides the scenario's seed (pass counts, starts, background traffic), as
      ``marvin run --seed``.
    - ``venv``: SUMO's virtual environment (default: this interpreter's environment where it has
      eclipse-sumo, else ``$MARVIN_VENV``, else the project's ``.venv``).

    A run that ran to its end returns its summary, whether ``status`` is ``complete`` or the
    time limit came first (``mapped``, ``incomplete``). One that aborted (the policy raised, returned an action outside the
    mask, or SUMO failed) raises :class:`marvin.RunAbortedError` after writing the folder: its
    ``summary`` (status ``aborted``) and ``out``, the policy's exception as ``__cause__``.
    Anything wrong before the run (a bad file, a folder marvin did not write, SUMO not set up,
    a SUMO run already going on) raises :class:`marvin.MarvinError`."""
    kwargs = {}
    if isinstance(policy, str):
        kwargs["method"] = policy
    elif isinstance(policy, Policy):
        kwargs.update(method=policy.name, weights=policy._weights, models=policy._models)
    elif policy is not None:
        kwargs.update(decider=_Decider(policy), name=_policy_name(policy))
    text, folder, aborted, cause = _marvin.run_scenario(
        str(scenario),
        traffic=traffic,
        out=None if out is None else str(out),
        seed=None if seed is None else int(seed),
        venv=None if venv is None else str(venv),
        **kwargs,
    )
    summary = json.loads(text)
    if aborted is not None:
        err = RunAbortedError(aborted)
        err.summary, err.out = summary, str(folder)
        raise err from cause
    return summary


RunAbortedError = _marvin.RunAbortedError
