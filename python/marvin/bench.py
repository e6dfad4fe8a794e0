"""``python -m marvin.bench --dataset DIR``: decisions per second of the greedy baseline written
in Python (numpy over :class:`marvin.VecEnv`) beside the Rust greedy (``Env::run``, as ``marvin
eval``) on the same episodes.

Both sides compute the same thing: per decision, the believed shortest times from the deciding
vehicle (a Dijkstra over the times the fleet believes), the nearest segment not yet mapped (ties:
the lowest index), the drive there and its passes; per episode, the return home and the cost.
So both reach the same cost on every episode, which the bench checks on each episode of the
setting once. The Python side asks VecEnv for only
the parts it reads (``action_mask`` and ``believed_distance``); the Rust side drives one episode
after another on one thread. The episodes' hidden states are drawn before the clock starts on
both sides (VecEnv keeps each episode's initial state after its first draw; a warm-up pass over
the setting's episodes fills it)."""

from __future__ import annotations

import argparse
import time

import numpy as np

from . import _marvin
from .env import _dataset_args
from .vec import VecEnv

GREEDY_PARTS = ("action_mask", "believed_distance")


def python_greedy(obs):
    """The nearest segment not yet mapped by the believed times (ties: the lowest index): the
    Rust greedy's choice."""
    d = np.where(obs["action_mask"][:, :-1] == 1, obs["believed_distance"], np.inf)
    return d.argmin(axis=1)


def _python(dataset, n_envs, episodes, threads, observe, kwargs):
    env = VecEnv(n_envs, dataset=dataset, observe=observe, threads=threads, **kwargs)
    obs = env.reset()
    if "believed_distance" not in observe:
        raise ValueError("the Python greedy reads believed_distance")
    # Warm-up: every episode of the setting drawn once.
    while env.finished < env.setting_episodes + n_envs:
        obs = env.step(python_greedy(obs))
    d0, f0, costs = env.decisions, env.finished, []
    t = time.perf_counter()
    while env.finished - f0 < episodes:
        obs = env.step(python_greedy(obs))
        done = obs["done"]
        if done.any():
            costs.extend(obs["cost_h"][done])
    s = time.perf_counter() - t
    return (env.decisions - d0) / s, float(np.mean(costs)), env.setting


def run(dataset, n_envs, episodes, threads=1, observe=GREEDY_PARTS, **kwargs):
    """(python rate, rust rate, python mean cost, rust mean cost), decisions per second."""
    py_rate, py_cost, s = _python(dataset, n_envs, episodes, threads, observe, kwargs)
    decisions, rust_s, rust_cost = _marvin.run_rust("greedy", episodes, *_dataset_args(s))
    return py_rate, decisions / rust_s, py_cost, rust_cost


def same_costs(dataset, **kwargs):
    """Every episode of the setting once, by the Python greedy through VecEnv (slot i plays
    episode i) and by the Rust greedy: (python mean cost, rust mean cost), hours."""
    env = VecEnv(1, dataset=dataset, observe=GREEDY_PARTS, **kwargs)
    count = env.setting_episodes
    env = VecEnv(count, dataset=dataset, observe=GREEDY_PARTS, **kwargs)
    obs, first = env.reset(), np.full(count, np.nan)
    while np.isnan(first).any():
        obs = env.step(python_greedy(obs))
        new = obs["done"] & np.isnan(first)
        first[new] = obs["cost_h"][new]
    s = env.setting
    _, _, rust_cost = _marvin.run_rust("greedy", count, *_dataset_args(s))
    total = 0.0
    for c in first:  # summed in order, as the Rust side sums
        total += c
    return total / count, rust_cost


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m marvin.bench", description=__doc__)
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--max-size", type=int, default=25)
    ap.add_argument("--agents", type=int, default=2)
    ap.add_argument("--n-envs", type=int, default=64)
    ap.add_argument("--episodes", type=int, default=2000)
    ap.add_argument("--threads", type=int, default=1,
                    help="rayon threads stepping VecEnv (default 1: like the one-thread Rust side)")
    ap.add_argument("--full", action="store_true",
                    help="VecEnv computes every observation part, not only what greedy reads")
    a = ap.parse_args(argv)
    observe = None if a.full else GREEDY_PARTS
    from .vec import PARTS

    py_rate, rust_rate, py_cost, rust_cost = run(
        a.dataset, a.n_envs, a.episodes, threads=a.threads, observe=observe or PARTS,
        max_size=a.max_size, agents=a.agents,
    )
    print(f"n <= {a.max_size}, {a.agents} agents, {a.n_envs} envs, {a.episodes} episodes, "
          f"VecEnv threads {a.threads}, parts {', '.join(observe or PARTS)}")
    print(f"python greedy through VecEnv: {py_rate:,.0f} decisions/s")
    print(f"rust greedy (Env::run):       {rust_rate:,.0f} decisions/s")
    print(f"python / rust: {py_rate / rust_rate:.0%}")
    py_once, rust_once = same_costs(a.dataset, max_size=a.max_size, agents=a.agents)
    print(f"every episode once, mean cost: python {py_once:.9f} h, rust {rust_once:.9f} h")


if __name__ == "__main__":
    main()
