"""The methods of ``marvin eval`` as policies over the Python environments, and an evaluation
loop that drives episodes from Python."""

from __future__ import annotations

from . import _marvin
from .env import MarvinAEC, Observation


class Policy:
    """A method of ``marvin eval`` (built in Rust by name: one place turns names into policies).

    ``act(observation)`` returns the action of the vehicle the observation is for: a segment, or
    ``n`` to retire. The policy decides on the episode the observation came from and is told of
    every later decision there; it is built afresh, seeded as ``marvin eval`` seeds it, for each
    new episode."""

    def __init__(self, name, models=None, weights=None, objective="paper"):
        # Kept for :func:`marvin.run_scenario`, which runs the method in Rust as `marvin run
        # --policy NAME --weights FILE --models DIR` does.
        self._models = None if models is None else str(models)
        self._weights = None if weights is None else str(weights)
        self._inner = _marvin.RustPolicy(
            name,
            None if models is None else str(models),
            None if weights is None else str(weights),
            objective,
        )

    @property
    def name(self):
        return self._inner.name

    def act(self, observation):
        if not isinstance(observation, Observation):
            raise TypeError(
                "a marvin policy acts on an observation of a marvin environment "
                f"(marvin.Observation), not on {type(observation).__name__}"
            )
        if isinstance(observation.episode, _marvin.SumoRun):
            # A SUMO environment's decision: the method runs in the co-simulation's thread, on
            # its environment, as `marvin run --policy NAME` runs it.
            return observation.episode.advise(
                self.name, observation.agent, observation.decisions, self._weights, self._models
            )
        return self._inner.act(observation.episode, observation.agent, observation.decisions)

    def __repr__(self):
        return f"marvin.policy({self.name!r})"


def policy(name, models=None, weights=None, objective="paper") -> Policy:
    """The method ``name`` (one of ``marvin.METHODS``; learned ones read their weights from
    ``models``, default the project's models folder or ``$MARVIN_MODELS``, or ``weights``)."""
    return Policy(name, models=models, weights=weights, objective=objective)


def _mean(xs):
    # Summed in order, as `marvin eval` sums, so that the means agree to the last bit.
    total = 0.0
    for x in xs:
        total += x
    return total / len(xs)


def _name_of(p, i):
    return getattr(p, "name", None) or f"policy{i}"


def evaluate(policies, dataset=None, episodes=None, **kwargs):
    """Drives every episode of a setting (as :func:`marvin.env` takes it) with each policy from
    Python, on the same hidden draws; returns ``{name: {"costs": [...], "mean_cost_h": ...,
    "decisions": ...}}``, costs in hours under the setting's objective, episodes in order.

    A policy is anything with ``act(observation) -> action`` (a :func:`marvin.policy`, or your
    own), or a list of them."""
    if not isinstance(policies, (list, tuple)):
        policies = [policies]
    if dataset is None:
        raise TypeError("dataset= is required")
    count = episodes
    if count is None:
        count = _marvin.episode_count(
            str(dataset), kwargs.get("split", "test"), kwargs.get("max_size", 25)
        )
    out = {}
    for i, p in enumerate(policies):
        costs, decisions = [], 0
        for e in range(count):
            env = MarvinAEC(dataset, episode=e, episodes=episodes, **kwargs)
            for agent in env.agent_iter():
                obs, _, term, trunc, _ = env.last()
                env.step(None if term or trunc else p.act(obs))
            r = env.episode.result()
            costs.append(r["cost_h"])
            decisions += r["decisions"]
        out[_name_of(p, i)] = {
            "costs": costs,
            "mean_cost_h": _mean(costs),
            "decisions": decisions,
        }
    return out
