"""A Python policy mapping a city in SUMO: `marvin.run_scenario` runs the scenario's
co-simulation in this process (libsumo imported into this interpreter) and asks the policy below
for the next target of every vehicle that reached its target.

The policy reads the observation dict of marvin's environments: each vehicle heads for the
nearest unmapped segment (free-flow time from where it is, `distance`) that no other working
vehicle is strictly nearer to (feature column `nearer_other`), and for the nearest unmapped one
where every segment left is nearer to someone else. It is compared with `greedy` (the nearest
unmapped segment by the fleet's believed times, run in Rust) on the same scenario and seed.

    python examples/python/sumo_policy.py                      # Krems, 400 segments, 5 vehicles
    python examples/python/sumo_policy.py --scenario FILE --out DIR --traffic macro
"""

from __future__ import annotations

import argparse
import pathlib

import numpy as np

import marvin

ROOT = pathlib.Path(__file__).resolve().parents[2]
NEARER_OTHER = marvin.FEATURE_NAMES.index("nearer_other")


def share_the_city(obs):
    """The nearest unmapped segment no other working vehicle is nearer to."""
    open_ = obs["action_mask"][:-1].astype(bool)
    d = obs["distance"][obs["position"]].astype(np.float64)
    mine = open_ & (obs["features"][:, NEARER_OTHER] == 0)
    pick = mine if mine.any() else open_
    return int(np.where(pick, d, np.inf).argmin())


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenario", default=str(ROOT / "scenarios" / "krems.toml"))
    ap.add_argument("--traffic", default="sumo", choices=["sumo", "macro", "none"])
    ap.add_argument("--out", default=str(ROOT / "runs" / "sumo-policy"),
                    help="result folders OUT/python and OUT/greedy")
    ap.add_argument("--seed", type=int, default=None)
    a = ap.parse_args(argv)
    out = pathlib.Path(a.out)
    results = {}
    for name, policy in (("python", share_the_city), ("greedy", marvin.policy("greedy"))):
        s = marvin.run_scenario(a.scenario, policy=policy, traffic=a.traffic,
                                out=out / name, seed=a.seed)
        results[name] = s
        print(f"{name:>7}: {s['status']}, coverage {100 * s['coverage']:.1f}%, "
              f"fleet {s['fleet_cost_h']:.3f} h, makespan {s['makespan_h']:.3f} h "
              f"({s['objective']}), {s['teleports']} teleports; results in {out / name}")
    return results


if __name__ == "__main__":
    main()
