"""The PettingZoo environments over a SUMO co-simulation of a scenario file, in this process:
``marvin.env(scenario=FILE, traffic="sumo")`` and ``marvin.parallel_env(...)``.

The co-simulation (``marvin run FILE --traffic sumo``) runs on a background thread and stops at
each decision (a vehicle reached its target) until the environment's ``step`` gives the action;
observations, spaces and rewards are those of the macro scenario environment."""

from __future__ import annotations

import json

import numpy as np
from pettingzoo import AECEnv, ParallelEnv

from . import _marvin
from .env import Observation, _action_index, _AECSteps, _declare, _name, _ParallelSteps


def _final_cost_h(summary):
    times = [a["time_s"] for a in summary["agents"]]
    if summary.get("objective") == "makespan":
        return max(times, default=0.0) / 3600.0
    return sum(times) / 3600.0


class _SumoCore:
    """What both SUMO environments share: the run, its spaces and its observations."""

    def _build(self, scenario, traffic="sumo", out=None, venv=None):
        self.setting = {"scenario": str(scenario), "traffic": traffic}
        # The spaces, before any SUMO run: the scenario's graph and fleet (SUMO's are the same).
        probe = _marvin.Episode.scenario(str(scenario), "none")
        self._features = probe.features
        _declare(self, probe.n, probe.agents, probe.features)
        self._run = _marvin.SumoRun(
            str(scenario),
            None if out is None else str(out),
            None if venv is None else str(venv),
        )
        self._decision = None
        self.summary = None
        self.out = None

    # --- the run -------------------------------------------------------------------------

    def _start_run(self):
        self.summary, self.out, self._decision = None, None, None
        self._cost_s = 0.0
        self._run.start()
        msg = self._run.wait()
        if msg[0] != "start":
            return self._take(msg)
        _, n, agents, features, distance, adjacency = msg
        if n != self.n or agents != len(self.possible_agents) or features != self._features:
            self._run.stop()
            raise _marvin.MarvinError(
                f"the SUMO run has {n} segments and {agents} vehicles, the environment's "
                f"spaces are for {self.n} and {len(self.possible_agents)}"
            )
        self._distance = np.frombuffer(distance, np.float32).reshape(n, n)
        self._adjacency = np.frombuffer(adjacency, np.int8).reshape(n, n)
        return self._take(self._run.wait())

    def _take(self, msg):
        """Takes the run's next message; returns the hours the last action added to the cost."""
        before = self._cost_s
        if msg[0] == "decide":
            (_, agent, decisions, features, mask, positions, clocks, retired, coverage,
             cost_s) = msg
            n, f = self.n, self._features
            self._decision = dict(
                agent=agent,
                decisions=decisions,
                features=np.frombuffer(features, np.float32).reshape(-1, n, f),
                mask=np.frombuffer(mask, np.int8),
                positions=positions,
                clocks=clocks,
                retired=retired,
                coverage=coverage,
            )
            self._cost_s = cost_s
            return (cost_s - before) / 3600.0
        if msg[0] == "end":
            _, text, out, aborted = msg
            summary = json.loads(text)
            self.summary, self.out = summary, str(out)
            if aborted is not None:
                err = _marvin.RunAbortedError(aborted)
                err.summary, err.out = summary, str(out)
                raise err
            return _final_cost_h(summary) - before / 3600.0
        raise _marvin.MarvinError(f"the SUMO run sent {msg[0]!r}")

    @property
    def done(self):
        return self.summary is not None

    # What the shared steps (_AECSteps, _ParallelSteps) ask of an environment.
    _what = "run"
    _ended = done

    def _deciding(self):
        if self.done or self._decision is None:
            return None
        return self._decision["agent"]

    def _act(self, agent, action):
        """Checks and sends ``agent``'s action; returns the reward."""
        a = _action_index(agent, action, self.n)
        mask = self._decision["mask"]
        if not 0 <= a <= self.n or not mask[a]:
            raise _marvin.InvalidActionError(
                f"action {a} of {agent}: the action mask forbids it (0..{self.n} are the "
                f"segments not yet mapped, {self.n} is retire)"
            )
        self._decision = None
        return -self._take(self._run.send(a))

    # --- what PettingZoo asks ---------------------------------------------------------------

    def observation_space(self, agent):
        return self.observation_spaces[agent]

    def action_space(self, agent):
        return self.action_spaces[agent]

    def observe(self, agent):
        a = self._index[agent]
        d = self._decision or getattr(self, "_last", None)
        if d is None:
            raise _marvin.EpisodeFinishedError("no SUMO run has started; call reset()")
        self._last = d
        mask = d["mask"].copy()
        if self._deciding() != a:
            mask[:] = 0
        obs = Observation(
            features=d["features"][a],
            distance=self._distance,
            adjacency=self._adjacency,
            position=int(d["positions"][a]),
            action_mask=mask,
        )
        obs.episode, obs.agent, obs.decisions = self._run, a, d["decisions"]
        return obs

    def _info(self, a):
        d = self._decision or getattr(self, "_last", None)
        info = {}
        if d is not None:
            info = {"coverage": d["coverage"], "clock_s": d["clocks"][a],
                    "decisions": d["decisions"]}
        if self.summary is not None:
            s = self.summary
            info.update(coverage=s["coverage"], clock_s=s["agents"][a]["time_s"])
            info["cost_h"] = _final_cost_h(s)
            info["result"] = s
        return info

    def _terminated(self, a):
        if self.done:
            return True
        d = self._decision
        return d is not None and bool(d["retired"][a])

    def state(self):
        d = self._decision or getattr(self, "_last", None)
        if d is None:
            return np.zeros((len(self.possible_agents), 2))
        return np.array(list(zip(d["positions"], d["clocks"])), dtype=np.float64)

    def close(self):
        self._run.stop()

    def __del__(self):
        run = getattr(self, "_run", None)
        if run is not None:
            try:
                run.stop()
            except Exception:
                pass

    def render(self):
        return None


class SumoAEC(_SumoCore, _AECSteps, AECEnv):
    """A SUMO co-simulation of a scenario file as a PettingZoo ``AECEnv``: the vehicle selected
    is the one that reached its target. ``reset`` starts a run (stopping one still going)."""

    metadata = {"name": "marvin_sumo_v0", "render_modes": [], "is_parallelizable": False}

    def __init__(self, scenario, traffic="sumo", out=None, venv=None):
        super().__init__()
        self.render_mode = None
        self._build(scenario, traffic, out, venv)
        self.agents = []

    def reset(self, seed=None, options=None):
        # As the macro scenario environment: the file fixes the seeds, `seed` changes nothing.
        self._last = None
        self._start_run()
        self.agents = list(self.possible_agents)
        self.rewards = {a: 0.0 for a in self.agents}
        self._cumulative_rewards = {a: 0.0 for a in self.agents}
        self.terminations = {a: self._terminated(self._index[a]) for a in self.agents}
        self.truncations = {a: False for a in self.agents}
        self.infos = {a: self._info(self._index[a]) for a in self.agents}
        nxt = self._deciding()
        self.agent_selection = _name(0 if nxt is None else nxt)


class SumoParallel(_SumoCore, _ParallelSteps, ParallelEnv):
    """The same runs as a PettingZoo ``ParallelEnv``: each step takes the action of the vehicle
    that must decide (the others' are ignored; their masks are all zero)."""

    metadata = {"name": "marvin_sumo_parallel_v0", "render_modes": []}

    def __init__(self, scenario, traffic="sumo", out=None, venv=None):
        self.render_mode = None
        self._build(scenario, traffic, out, venv)
        self.agents = []

    def reset(self, seed=None, options=None):
        self._last = None
        self._start_run()
        self.agents = list(self.possible_agents)
        obs = {a: self.observe(a) for a in self.agents}
        return obs, {a: self._info(self._index[a]) for a in self.agents}
