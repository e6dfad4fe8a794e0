"""Trains a small routing policy with REINFORCE over marvin.VecEnv, then compares it with the
greedy and re-planning baselines on the test split through marvin.evaluate.

The policy scores every segment with a linear function of its node features (the 15 columns of
``marvin.FEATURE_NAMES``) and picks a segment open in the action mask by a softmax over the
scores (it never retires). Training: episodes of the train split (n <= max size) stepped in
batches by VecEnv; the return-to-go of each decision (minus the hours left to the episode's end)
minus a baseline (least squares of the return on the share and the count of segments still
unmapped) weighs the log-probability gradient; Adam steps the weights. numpy only.

    python examples/python/train_policy.py --dataset data/small
    python examples/python/train_policy.py --dataset data/small --iterations 3 --n-envs 4 --steps 8
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

import marvin


def logits(w, x, mask):
    """Scores (B, W) of features x (B, W, F), -inf outside the segments of the mask."""
    s = x @ w[:-1] + w[-1]
    return np.where(mask == 1, s, -np.inf)


def softmax(z):
    z = z - z.max(axis=-1, keepdims=True)
    e = np.exp(z)
    return e / e.sum(axis=-1, keepdims=True)


class Linear:
    """The trained policy for marvin.evaluate: the most likely open segment."""

    name = "reinforce-linear"

    def __init__(self, w):
        self.w = w

    def act(self, obs):
        z = logits(self.w, obs["features"][None], obs["action_mask"][None, :-1])
        return int(z[0].argmax())


class Adam:
    def __init__(self, size, lr):
        self.m, self.v, self.t, self.lr = np.zeros(size), np.zeros(size), 0, lr

    def step(self, w, g):
        self.t += 1
        self.m = 0.9 * self.m + 0.1 * g
        self.v = 0.999 * self.v + 0.001 * g * g
        mh, vh = self.m / (1 - 0.9**self.t), self.v / (1 - 0.999**self.t)
        return w + self.lr * mh / (np.sqrt(vh) + 1e-8)  # ascent


def rollout(env, obs, w, steps, rng):
    """`steps` batched decisions sampled from the policy: features, masks, actions, rewards,
    ends, and the last observation."""
    b = env.n_envs
    xs, ms, acts, rews, dones = [], [], [], [], []
    for _ in range(steps):
        x = obs["features"].copy()
        m = obs["action_mask"][:, :-1].copy()
        p = softmax(logits(w, x, m))
        a = np.minimum((p.cumsum(axis=1) <= rng.random((b, 1))).sum(axis=1), x.shape[1] - 1)
        a = np.where(m[np.arange(b), a] == 1, a, p.argmax(axis=1))  # rounding at the top end
        obs = env.step(a)
        xs.append(x), ms.append(m), acts.append(a)
        rews.append(obs["reward"].copy()), dones.append(obs["done"].copy())
    return np.array(xs), np.array(ms), np.array(acts), np.array(rews), np.array(dones), obs


def returns(rews, dones):
    """Return-to-go of every decision whose episode ends within the rollout, and which ones."""
    ret = np.zeros(rews.shape[1])
    ends = np.zeros(rews.shape[1], bool)
    g, keep = np.zeros_like(rews), np.zeros_like(dones)
    for t in range(len(rews) - 1, -1, -1):
        ret = np.where(dones[t], 0.0, ret) + rews[t]
        ends |= dones[t]
        g[t], keep[t] = ret, ends
    return g, keep


def train(dataset, iterations, n_envs, steps, lr, seed, max_size, log):
    """Trains; returns the weights and the curve: per iteration, the mean cost (hours) of the
    training episodes that ended in it under the sampling policy."""
    rng = np.random.default_rng(seed)
    env = marvin.VecEnv(n_envs, dataset=dataset, split="train", max_size=max_size,
                        observe=("features", "action_mask"), seed=seed)
    f = env.features
    w = np.zeros(f + 1)
    opt = Adam(f + 1, lr)
    obs = env.reset()
    acc = np.zeros(n_envs)  # each slot's rewards so far in its episode
    curve = []
    for it in range(iterations):
        x, m, a, rews, dones, obs = rollout(env, obs, w, steps, rng)
        costs = []
        for t in range(steps):
            acc += rews[t]
            costs.extend(-acc[dones[t]])
            acc[dones[t]] = 0.0
        curve.append(float(np.mean(costs)) if costs else None)
        g, keep = returns(rews, dones)
        t_idx, b_idx = np.nonzero(keep)
        if len(t_idx) == 0:
            continue
        xs, ms, acts, gs = x[t_idx, b_idx], m[t_idx, b_idx], a[t_idx, b_idx], g[t_idx, b_idx]
        # Baseline: least squares of the return on the share of segments still unmapped.
        share = ms.sum(axis=1) / ms.shape[1]
        basis = np.stack([np.ones_like(share), share, share**2], axis=1)
        coef, *_ = np.linalg.lstsq(basis, gs, rcond=None)
        adv = gs - basis @ coef
        adv = adv / (adv.std() + 1e-8)
        p = softmax(logits(w, xs, ms))
        xa = xs[np.arange(len(acts)), acts]
        expected = np.einsum("nw,nwf->nf", p, xs)
        grad = np.append(((xa - expected) * adv[:, None]).mean(axis=0), 0.0)  # bias cancels
        w = opt.step(w, grad)
        if log and (it % max(1, iterations // 10) == 0 or it == iterations - 1):
            shown = "-" if curve[-1] is None else f"{curve[-1]:.4f} h"
            print(f"iteration {it:4d}: {len(acts):6d} decisions, {len(costs):3d} episodes "
                  f"ended, their mean cost {shown}")
    return w, curve, env.finished


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--max-size", type=int, default=25)
    ap.add_argument("--iterations", type=int, default=200)
    ap.add_argument("--n-envs", type=int, default=32)
    ap.add_argument("--steps", type=int, default=64)
    ap.add_argument("--lr", type=float, default=0.05)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", help="write the curve, the weights and the comparison here")
    a = ap.parse_args(argv)
    t = time.perf_counter()
    w, curve, episodes = train(a.dataset, a.iterations, a.n_envs, a.steps, a.lr, a.seed,
                               a.max_size, log=True)
    train_s = time.perf_counter() - t
    print(f"trained on {episodes} episodes in {train_s:.1f} s")
    for name, x in sorted(zip(marvin.FEATURE_NAMES, w), key=lambda p: -abs(p[1]))[:5]:
        print(f"  weight {name:22s} {x:+.3f}")
    learned = Linear(w)
    res = marvin.evaluate([learned, marvin.policy("greedy"), marvin.policy("replan")],
                          dataset=a.dataset, split="test", max_size=a.max_size)
    for name, r in res.items():
        print(f"test n <= {a.max_size}: {name:18s} mean cost {r['mean_cost_h']:.4f} h "
              f"over {len(r['costs'])} episodes")
    out = {"curve": curve, "weights": w.tolist(), "train_s": train_s, "episodes": episodes,
           "test": {k: v["mean_cost_h"] for k, v in res.items()},
           "test_costs": {k: v["costs"] for k, v in res.items()}}
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(out, fh, indent=1)
    return out


if __name__ == "__main__":
    main()
