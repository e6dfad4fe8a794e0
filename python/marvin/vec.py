"""Many ``marvin eval`` episodes stepped together in Rust, the GIL released.

``VecEnv(n_envs, dataset=..., observe=None, threads=None, ...)`` plays episodes ``episode,
episode + 1, ...`` in its slots; an episode that ends is replaced by the slot's next one (``e +
n_envs``, cycling over the setting's episodes). Arrays are padded to ``W`` = segments of the
largest graph of the setting:

- ``features``: (n_envs, W, F) float32, the deciding vehicle's node features (zero rows past n).
- ``action_mask``: (n_envs, W + 1) int8, the segments not yet mapped, then retire at column W.
- ``believed_distance``: (n_envs, W) float64, believed shortest times (seconds) from the deciding
  vehicle's segment to every segment (``Env::believed_distances``: what the greedy baseline
  reads; its own segment is its shortest cycle; inf past n).
- ``agent``, ``position``, ``n``: (n_envs,) int64, who decides, where it is, the graph's size.
- ``reward``: (n_envs,) float64, minus the hours the last decision added to the cost.
- ``done``: (n_envs,) bool, the slot's episode ended at this step; ``cost_h`` its cost (NaN else).

``observe`` names the parts to compute (default: all of the first six); ``reward``, ``done`` and
``cost_h`` always come. The arrays are read-only views of memory the Rust side owns and rewrites
at every step: copy what you keep (``obs["features"].copy()``), and do not read them from another
thread while ``step`` runs.

An action is a segment of the slot's graph, or ``W`` to retire.
"""

from __future__ import annotations

import numpy as np

from . import _marvin
from .env import _dataset_args, _setting

PARTS = ("features", "action_mask", "believed_distance", "agent", "position", "n")
"""The observation parts a :class:`VecEnv` can compute."""

_ALWAYS = ("reward", "done", "cost_h")


class _View:
    """An array of the Rust side for numpy; it holds the owner, so a view keeps the memory."""

    __slots__ = ("_owner", "__array_interface__")

    def __init__(self, owner, addr, shape, typestr, writable):
        self._owner = owner
        self.__array_interface__ = {
            "data": (addr, not writable),
            "shape": tuple(shape),
            "typestr": typestr,
            "version": 3,
        }


class VecEnv:
    """``n_envs`` episodes of one setting (the arguments of :func:`marvin.env`), plus
    ``observe`` (the parts to compute, see :data:`PARTS`; default all) and ``threads`` (rayon
    threads that step the slots; 1 steps them on the calling thread; default one per core or
    ``RAYON_NUM_THREADS``)."""

    def __init__(self, n_envs, dataset=None, observe=None, threads=None, **kwargs):
        s = _setting(dataset, kwargs)
        if "scenario" in s:
            raise TypeError("VecEnv plays the episodes of a dataset; a scenario is one episode")
        self.setting = s
        if observe is None:
            observe = PARTS
        if isinstance(observe, str):
            observe = (observe,)
        observe = tuple(observe)
        unknown = [p for p in observe if p not in PARTS]
        if unknown:
            raise _marvin.MarvinError(
                f"unknown observation part(s) {', '.join(map(repr, unknown))}; known: "
                f"{', '.join(PARTS)}"
            )
        self.observe = observe
        self._core = _marvin.VecCore(
            int(n_envs),
            *_dataset_args(s),
            list(observe),
            None if threads is None else int(threads),
        )
        self.n_envs = int(n_envs)
        self.width = self._core.width
        self.features = self._core.features
        arrays = {
            name: np.asarray(_View(self._core, *view))
            for name, view in self._core.buffers()
        }
        self._actions = arrays.pop("actions")
        self._out = {k: arrays[k] for k in observe + _ALWAYS}

    @property
    def decisions(self):
        """Decisions stepped so far, over all slots."""
        return self._core.decisions

    @property
    def finished(self):
        """Episodes finished so far."""
        return self._core.finished

    @property
    def setting_episodes(self):
        """Episodes of the setting (the slots cycle over them)."""
        return self._core.setting_episodes

    def episodes(self):
        """The episode each slot is playing."""
        return self._core.episodes()

    def reset(self):
        """The current observations of every slot (see the module's docs)."""
        self._core.observe()
        return dict(self._out)

    def step(self, actions):
        """One decision in every slot: ``actions[i]`` (an integer) for slot i."""
        shape = np.shape(actions)
        if shape != (self.n_envs,):
            raise _marvin.InvalidActionError(
                f"actions must have shape ({self.n_envs},), not {shape}"
            )
        try:
            np.copyto(self._actions, actions, casting="same_kind")
        except TypeError as e:
            raise _marvin.InvalidActionError(f"actions must be integers: {e}") from None
        self._core.step()
        return dict(self._out)
