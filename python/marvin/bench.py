"""``python -m marvin.bench --dataset DIR``: decisions per second of a greedy policy written in
Python (numpy, on the features of :class:`marvin.VecEnv`) beside the same episodes driven by the
Rust greedy baseline (``Env::run``, as ``marvin eval``)."""

from __future__ import annotations

import argparse
import time

import numpy as np

from . import _marvin
from .vec import VecEnv

DISTANCE = 7  # "distance_from_agent"


def python_greedy(obs):
    """The nearest segment not yet mapped by the free-flow distance column (ties: lowest)."""
    d = np.where(obs["action_mask"][:, :-1] == 1, obs["features"][:, :, DISTANCE], np.inf)
    return d.argmin(axis=1)


def run(dataset, n_envs, episodes, **kwargs):
    env = VecEnv(n_envs, dataset=dataset, **kwargs)
    obs = env.reset()
    t = time.perf_counter()
    while env.finished < episodes:
        obs = env.step(python_greedy(obs))
    py_s = time.perf_counter() - t
    py_rate = env.decisions / py_s
    s = env.setting
    decisions, rust_s, _ = _marvin.run_rust(
        "greedy", episodes, s["dataset"], s["split"], s["max_size"], s["agents"],
        s["episode"], s["episodes"], s["objective"], s["traffic"], s["passes"], s["seed"],
    )
    rust_rate = decisions / rust_s
    return py_rate, rust_rate


def main(argv=None):
    ap = argparse.ArgumentParser(prog="python -m marvin.bench", description=__doc__)
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--max-size", type=int, default=25)
    ap.add_argument("--agents", type=int, default=2)
    ap.add_argument("--n-envs", type=int, default=64)
    ap.add_argument("--episodes", type=int, default=2000)
    a = ap.parse_args(argv)
    py_rate, rust_rate = run(a.dataset, a.n_envs, a.episodes, max_size=a.max_size, agents=a.agents)
    print(f"n <= {a.max_size}, {a.agents} agents, {a.n_envs} envs, {a.episodes} episodes")
    print(f"python greedy through VecEnv: {py_rate:,.0f} decisions/s")
    print(f"rust greedy (Env::run):       {rust_rate:,.0f} decisions/s")
    print(f"python / rust: {py_rate / rust_rate:.0%}")


if __name__ == "__main__":
    main()
