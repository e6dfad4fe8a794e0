"""Many ``marvin eval`` episodes stepped together in Rust, the GIL released.

``VecEnv(n_envs, dataset=..., ...)`` plays episodes ``episode, episode + 1, ...`` in its slots;
an episode that ends is replaced by the slot's next one (``e + n_envs``, cycling over the
setting's episodes). Arrays are padded to ``W`` = segments of the largest graph of the setting:

- ``features``: (n_envs, W, F) float32, the deciding vehicle's node features (zero rows past n).
- ``action_mask``: (n_envs, W + 1) int8, the segments not yet mapped, then retire at column W.
- ``agent``, ``position``, ``n``: (n_envs,) int64, who decides, where it is, the graph's size.
- ``reward``: (n_envs,) float64, minus the hours the last decision added to the cost.
- ``done``: (n_envs,) bool, the slot's episode ended at this step; ``cost_h`` its cost (NaN else).

An action is a segment of the slot's graph, or ``W`` to retire.
"""

from __future__ import annotations

import numpy as np

from . import _marvin
from .env import _setting


class VecEnv:
    """``n_envs`` episodes of one setting (the arguments of :func:`marvin.env`)."""

    def __init__(self, n_envs, dataset=None, **kwargs):
        s = _setting(dataset, kwargs)
        self.setting = s
        self._core = _marvin.VecCore(
            int(n_envs),
            s["dataset"],
            s["split"],
            s["max_size"],
            s["agents"],
            s["episode"],
            s["episodes"],
            s["objective"],
            s["traffic"],
            s["passes"],
            s["seed"],
        )
        self.n_envs = int(n_envs)
        self.width = self._core.width
        self.features = self._core.features

    @property
    def decisions(self):
        """Decisions stepped so far, over all slots."""
        return self._core.decisions

    @property
    def finished(self):
        """Episodes finished so far."""
        return self._core.finished

    def episodes(self):
        """The episode each slot is playing."""
        return self._core.episodes()

    def _wrap(self, out):
        features, mask, agent, position, n, reward, done, cost = out
        b, w = self.n_envs, self.width
        return {
            "features": np.frombuffer(features, np.float32).reshape(b, w, self.features),
            "action_mask": np.frombuffer(mask, np.int8).reshape(b, w + 1),
            "agent": np.asarray(agent, np.int64),
            "position": np.asarray(position, np.int64),
            "n": np.asarray(n, np.int64),
            "reward": np.asarray(reward, np.float64),
            "done": np.frombuffer(done, np.uint8).astype(bool),
            "cost_h": np.asarray(cost, np.float64),
        }

    def reset(self):
        """The current observations of every slot (see the module's docs)."""
        return self._wrap(self._core.observe())

    def step(self, actions):
        """One decision in every slot: ``actions[i]`` for slot i."""
        actions = np.asarray(actions).astype(np.int64, copy=False)
        if actions.shape != (self.n_envs,):
            raise _marvin.InvalidActionError(
                f"actions must have shape ({self.n_envs},), not {actions.shape}"
            )
        return self._wrap(self._core.step(actions.tolist()))
