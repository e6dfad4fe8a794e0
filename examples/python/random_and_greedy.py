"""A random and a greedy agent on marvin's PettingZoo AEC environment.

    python examples/python/random_and_greedy.py --dataset DIR [--episodes 3]

The random agent samples a legal action from the action mask; the greedy one is marvin's greedy
baseline (the nearest segment not yet mapped by the believed times), acting on the same episodes.
"""

import argparse

import numpy as np

import marvin


def play(env, act):
    """One episode with `act(observation) -> action`; returns its cost in hours."""
    total = 0.0
    for agent in env.agent_iter():
        obs, reward, terminated, truncated, info = env.last()
        total += reward
        env.step(None if terminated or truncated else act(obs))
    assert abs(total + info["cost_h"]) < 1e-9  # the rewards sum to minus the cost
    return info["cost_h"]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--episodes", type=int, default=3)
    a = ap.parse_args()
    rng = np.random.default_rng(0)
    greedy = marvin.policy("greedy")
    agents = {
        "random": lambda obs: int(rng.choice(np.flatnonzero(obs["action_mask"]))),
        "greedy": greedy.act,
    }
    for e in range(a.episodes):
        row = []
        for name, act in agents.items():
            env = marvin.env(dataset=a.dataset, episode=e)
            row.append(f"{name} {play(env, act):.3f} h")
        print(f"episode {e}: " + ", ".join(row))


if __name__ == "__main__":
    main()
