"""The PettingZoo environments over one ``marvin eval`` episode.

An observation is an :class:`Observation` (a ``dict``):

- ``features``: n × F float32, the deciding vehicle's node features (``marvin.FEATURE_NAMES``,
  each column scaled by its maximum, in [0, 1]).
- ``distance``: n × n float32, free-flow shortest times between segments, seconds (row = from).
- ``adjacency``: n × n int8, 1 where segment j can be entered from the end of segment i.
- ``position``: the segment the vehicle is on.
- ``action_mask``: n + 1 int8, the segments not yet mapped, then retire (open only where the
  objective allows it and another vehicle still works). All zero for a vehicle that is not
  deciding, has retired, or once the episode has ended.

The action is ``Discrete(n + 1)``: the next target segment, or ``n`` to retire.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces
from pettingzoo import AECEnv, ParallelEnv

from . import _marvin

DEFAULTS = dict(
    split="test",
    max_size=25,
    agents=2,
    episode=0,
    episodes=None,
    objective="paper",
    traffic="macro",
    passes="uniform:3",
    seed=0,
)


class Observation(dict):
    """An observation dict that also knows which episode and decision it was taken at, so that
    a :func:`marvin.policy` can act on the episode itself (``obs.episode``, ``obs.agent``,
    ``obs.decisions``)."""

    __slots__ = ("episode", "agent", "decisions")

    def __deepcopy__(self, memo):
        import copy

        out = Observation({k: copy.deepcopy(v, memo) for k, v in self.items()})
        out.episode, out.agent, out.decisions = self.episode, self.agent, self.decisions
        return out

    def __reduce__(self):
        return (dict, (dict(self),))


def _setting(dataset, kwargs):
    kwargs = dict(kwargs)
    scenario = kwargs.pop("scenario", None)
    if scenario is not None:
        if dataset is not None:
            raise TypeError("give dataset= or scenario=, not both")
        extra = sorted(set(kwargs) - {"traffic"})
        if extra:
            raise TypeError(
                f"a scenario environment takes traffic= only (the scenario file fixes the "
                f"region, the fleet, the objective and the seeds), not {', '.join(extra)}"
            )
        return {"scenario": str(scenario), "traffic": kwargs.get("traffic", "macro")}
    unknown = sorted(set(kwargs) - set(DEFAULTS))
    if unknown:
        raise TypeError(
            f"unknown argument(s) {', '.join(unknown)}; known: dataset, {', '.join(DEFAULTS)}"
        )
    if dataset is None:
        raise TypeError(
            "dataset= (a folder from `marvin dataset generate`) or scenario= (a scenario file) "
            "is required"
        )
    s = dict(DEFAULTS)
    s.update(kwargs)
    s["dataset"] = str(dataset)
    return s


def _dataset_args(s):
    """A dataset setting's values in the order the Rust constructors take them."""
    keys = ("dataset", "split", "max_size", "agents", "episode", "episodes", "objective",
            "traffic", "passes", "seed")
    return tuple(s[k] for k in keys)


def _episode(s):
    if "scenario" in s:
        return _marvin.Episode.scenario(s["scenario"], s["traffic"])
    return _marvin.Episode(*_dataset_args(s))


def _name(a):
    return f"vehicle_{a}"


def _declare(env, n, agents, features):
    """Sets an environment's agents and spaces: `agents` vehicles on `n` segments, `features`
    node feature columns (the dataset, scenario and SUMO environments declare the same)."""
    env.n = n
    env.possible_agents = [_name(a) for a in range(agents)]
    env._index = {name: a for a, name in enumerate(env.possible_agents)}
    obs_space = spaces.Dict(
        {
            "features": spaces.Box(0.0, 1.0, (n, features), np.float32),
            "distance": spaces.Box(0.0, np.inf, (n, n), np.float32),
            "adjacency": spaces.Box(0, 1, (n, n), np.int8),
            "position": spaces.Discrete(n),
            "action_mask": spaces.Box(0, 1, (n + 1,), np.int8),
        }
    )
    env.observation_spaces = {a: obs_space for a in env.possible_agents}
    env.action_spaces = {a: spaces.Discrete(n + 1) for a in env.possible_agents}


def _action_index(agent, action, n):
    """The deciding `agent`'s action as an int (the mask is checked where the episode is)."""
    if action is None:
        raise _marvin.InvalidActionError(
            f"{agent} is deciding and got no action (None is for finished vehicles)"
        )
    try:
        return int(action)
    except (TypeError, ValueError):
        raise _marvin.InvalidActionError(
            f"action {action!r} of {agent} is not an integer of Discrete({n + 1})"
        ) from None


class _Core:
    """What both environments share: the episode, its spaces and its observations."""

    def _build(self, dataset, kwargs):
        self.setting = _setting(dataset, kwargs)
        self.episode = _episode(self.setting)
        _declare(self, self.episode.n, self.episode.agents, self.episode.features)
        self._static()

    def _static(self):
        n = self.n
        self._distance = np.frombuffer(self.episode.distance(), np.float32).reshape(n, n)
        self._adjacency = np.frombuffer(self.episode.adjacency(), np.int8).reshape(n, n)

    def _new_episode(self, seed, options):
        # A scenario's episode is fixed by its file (its seeds): `seed` changes nothing there.
        if seed is not None and "seed" in self.setting:
            self.setting["seed"] = int(seed)
        # The one option is "episode"; others are ignored, as PettingZoo environments do.
        if options and "episode" in options and "episode" in self.setting:
            self.setting["episode"] = int(options["episode"])
        ep = _episode(self.setting)
        if ep.n != self.n:
            raise _marvin.MarvinError(
                f"episode {self.setting['episode']} is on a graph of {ep.n} segments, this "
                f"environment's spaces are for {self.n}; make a new environment for it"
            )
        self.episode = ep
        self._static()

    def observation_space(self, agent):
        return self.observation_spaces[agent]

    def action_space(self, agent):
        return self.action_spaces[agent]

    def observe(self, agent):
        a = self._index[agent]
        ep = self.episode
        features = np.frombuffer(ep.observe(a), np.float32).reshape(self.n, ep.features)
        mask = np.frombuffer(ep.mask(a), np.int8).copy()
        if ep.next_agent() != a:
            mask[:] = 0
        obs = Observation(
            features=features,
            distance=self._distance,
            adjacency=self._adjacency,
            position=ep.position(a),
            action_mask=mask,
        )
        obs.episode, obs.agent, obs.decisions = ep, a, ep.decisions
        return obs

    def _info(self, a):
        ep = self.episode
        info = {"coverage": ep.coverage, "clock_s": ep.clock(a), "decisions": ep.decisions}
        r = ep.result()
        if r is not None:
            info["cost_h"] = r["cost_h"]
            info["result"] = r
        return info

    # What the shared steps (_AECSteps, _ParallelSteps) ask of an environment.
    _what = "episode"

    @property
    def _ended(self):
        return self.episode.done

    def _deciding(self):
        return self.episode.next_agent()

    def _terminated(self, a):
        return self.episode.done or self.episode.is_retired(a)

    def _act(self, agent, action):
        """Steps the episode with ``agent``'s action; returns the reward."""
        action = _action_index(agent, action, self.n)
        return self.episode.step(self._index[agent], action)

    def state(self):
        """The fleet's positions and clocks (public knowledge), as an array of (segment, clock)."""
        ep = self.episode
        return np.array(
            [(ep.position(a), ep.clock(a)) for a in range(ep.agents)], dtype=np.float64
        )

    def close(self):
        pass

    def render(self):
        return None


class _AECSteps:
    """PettingZoo's AEC step, for a core that gives ``_ended``, ``_act(agent, action)`` (the
    reward), ``_terminated(index)`` and ``_deciding()`` (the index of the vehicle that decides
    next, or None): the dataset, scenario and SUMO environments step alike."""

    def step(self, action):
        agent = self.agent_selection
        if self.terminations[agent] or self.truncations[agent]:
            self._was_dead_step(action)
            return
        if self._ended:
            raise _marvin.EpisodeFinishedError(f"the {self._what} has ended; call reset()")
        reward = self._act(agent, action)
        self._cumulative_rewards[agent] = 0.0
        self.rewards = {a: 0.0 for a in self.agents}
        self.rewards[agent] = reward
        for a in self.agents:
            i = self._index[a]
            self.infos[a] = self._info(i)
            if self._terminated(i):
                self.terminations[a] = True
        nxt = self._deciding()
        if nxt is not None:
            self.agent_selection = _name(nxt)
        self._accumulate_rewards()
        self._deads_step_first()


class _ParallelSteps:
    """PettingZoo's parallel step over the same core as :class:`_AECSteps`."""

    def deciding(self):
        """The vehicles that must decide now."""
        a = self._deciding()
        return [] if a is None else [_name(a)]

    def step(self, actions):
        if self._ended or not self.agents:
            raise _marvin.EpisodeFinishedError(f"the {self._what} has ended; call reset()")
        rewards = {a: 0.0 for a in self.agents}
        for agent in self.deciding():
            if agent not in actions:
                raise _marvin.InvalidActionError(f"{agent} must decide and has no action")
            rewards[agent] += self._act(agent, actions[agent])
        live = list(self.agents)
        obs = {a: self.observe(a) for a in live}
        infos = {a: self._info(self._index[a]) for a in live}
        terminations = {a: self._terminated(self._index[a]) for a in live}
        truncations = {a: False for a in live}
        self.agents = [a for a in live if not terminations[a]]
        return obs, rewards, terminations, truncations, infos


class MarvinAEC(_Core, _AECSteps, AECEnv):
    """One ``marvin eval`` episode as a PettingZoo ``AECEnv``: the vehicle selected is the one
    that reached its target (the working vehicle with the lowest clock)."""

    metadata = {"name": "marvin_v0", "render_modes": [], "is_parallelizable": False}

    def __init__(self, dataset=None, **kwargs):
        super().__init__()
        self.render_mode = None
        self._build(dataset, kwargs)
        self._start()

    def _start(self):
        self.agents = list(self.possible_agents)
        self.rewards = {a: 0.0 for a in self.agents}
        self._cumulative_rewards = {a: 0.0 for a in self.agents}
        self.terminations = {a: False for a in self.agents}
        self.truncations = {a: False for a in self.agents}
        self.infos = {a: self._info(self._index[a]) for a in self.agents}
        self.agent_selection = _name(self.episode.next_agent())

    def reset(self, seed=None, options=None):
        self._new_episode(seed, options)
        self._start()


class MarvinParallel(_Core, _ParallelSteps, ParallelEnv):
    """The same episodes as a PettingZoo ``ParallelEnv``: each step takes the action of the
    vehicle that must decide (the others' actions are ignored; their masks are all zero)."""

    metadata = {"name": "marvin_parallel_v0", "render_modes": []}

    def __init__(self, dataset=None, **kwargs):
        self.render_mode = None
        self._build(dataset, kwargs)
        self.agents = list(self.possible_agents)

    def reset(self, seed=None, options=None):
        self._new_episode(seed, options)
        self.agents = list(self.possible_agents)
        obs = {a: self.observe(a) for a in self.agents}
        return obs, {a: self._info(self._index[a]) for a in self.agents}


def _sumo(dataset, kwargs):
    """The arguments of a SUMO scenario environment, or None for another environment."""
    if kwargs.get("traffic") != "sumo" or "scenario" not in kwargs:
        return None
    if dataset is not None:
        raise TypeError("give dataset= or scenario=, not both")
    extra = sorted(set(kwargs) - {"scenario", "traffic", "out", "venv"})
    if extra:
        raise TypeError(
            f"a SUMO scenario environment takes traffic=, out= and venv= only (the scenario "
            f"file fixes the region, the fleet, the objective and the seeds), not {', '.join(extra)}"
        )
    return kwargs


def env(dataset=None, **kwargs) -> MarvinAEC:
    """Episode ``episode`` of a ``marvin eval`` setting as a PettingZoo ``AECEnv``; or, with
    ``scenario=FILE`` (and ``traffic="macro"`` or ``"none"``), the episode ``marvin run FILE
    --traffic macro|none`` runs: the scenario's whole region, fleet draw and objective.

    Arguments (keywords, as ``marvin eval``'s options): ``dataset`` (a folder from ``marvin
    dataset generate``), ``split="test"``, ``max_size=25`` (the test bucket), ``agents=2``,
    ``episode=0``, ``episodes=None`` (how many the setting has; default one per graph),
    ``objective="paper"``, ``traffic="macro"`` or ``"none"``, ``passes="uniform:3"``, ``seed=0``.

    With ``scenario=FILE, traffic="sumo"`` the episode is a SUMO co-simulation in this process
    (``marvin run FILE --traffic sumo``), stepped one decision at a time (:mod:`marvin.sumo`);
    ``out=`` is its result folder (default the scenario's), ``venv=`` SUMO's environment.
    """
    s = _sumo(dataset, kwargs)
    if s is not None:
        from .sumo import SumoAEC

        return SumoAEC(**s)
    return MarvinAEC(dataset, **kwargs)


def parallel_env(dataset=None, **kwargs) -> MarvinParallel:
    """The same episode as :func:`env`, as a PettingZoo ``ParallelEnv``."""
    s = _sumo(dataset, kwargs)
    if s is not None:
        from .sumo import SumoParallel

        return SumoParallel(**s)
    return MarvinParallel(dataset, **kwargs)
