"""Solves marvin solver instances with PyVRP, an independent public VRP solver (tests/solver.rs).

Reads a JSON list of instances from argv[1] and writes, to argv[2], one list of routes per
instance (one list of site indices per vehicle), which the Rust test prices with marvin's own
`tour_cost`. Each instance: `cost` (locations x locations, seconds), `cycle` (per location),
`starts`, `sites` (locations, repeated per pass), and `balanced` (true: every vehicle takes
exactly S/L sites, expressed as a capacity of S/L with unit deliveries; only asked where L
divides S, since PyVRP has no lower bound on a route's load).

Every site is its own PyVRP location, so two passes of one segment are two clients whose
mutual distance is the segment's shortest cycle. Each vehicle is a vehicle type of its own
with its start as start and end depot. Distances are integers in PyVRP: milliseconds here.
PyVRP cannot express marvin's makespan objective (it minimises distance and duration sums).
"""

import json
import sys

from pyvrp import Model
from pyvrp.stop import MaxIterations

SCALE = 1000.0  # seconds -> integer milliseconds


def leg(inst, a, b):
    return inst["cycle"][a] if a == b else inst["cost"][a][b]


def solve(inst, seed):
    starts, sites = inst["starts"], inst["sites"]
    vehicles = len(starts)
    m = Model()
    depot_locs = [m.add_location(0, 0) for _ in starts]
    depots = [m.add_depot(loc) for loc in depot_locs]
    site_locs = [m.add_location(0, 0) for _ in sites]
    clients = [m.add_client(loc, delivery=[1]) for loc in site_locs]
    share = len(sites) // vehicles
    for k, d in enumerate(depots):
        cap = [share] if inst["balanced"] else [len(sites)]
        m.add_vehicle_type(1, capacity=cap, start_depot=d, end_depot=d)
    q = lambda t: int(round(t * SCALE))
    # Depot k -> site i: leave the start (a site on the start segment costs its cycle);
    # site i -> depot k: back to the start (nothing when the site is on it).
    for k, s in enumerate(starts):
        for i, loc in enumerate(sites):
            m.add_edge(depot_locs[k], site_locs[i], q(leg(inst, s, loc)))
            back = 0.0 if loc == s else inst["cost"][loc][s]
            m.add_edge(site_locs[i], depot_locs[k], q(back))
        for j in range(vehicles):
            m.add_edge(depot_locs[k], depot_locs[j], 0)
    for i, a in enumerate(sites):
        for j, b in enumerate(sites):
            if i != j:
                m.add_edge(site_locs[i], site_locs[j], q(leg(inst, a, b)))
    res = m.solve(stop=MaxIterations(2000), seed=seed, display=False)
    sol = res.best
    if not sol.is_feasible():
        raise SystemExit(f"pyvrp: no feasible solution (balanced={inst['balanced']})")
    routes = [[] for _ in starts]
    for r in sol.routes():
        # The schedule's client activities carry 0-based client (= site) indices.
        routes[r.vehicle_type()] = [a.idx for a in r.schedule() if a.is_client()]
    return routes


def main():
    with open(sys.argv[1]) as f:
        instances = json.load(f)
    out = [solve(inst, seed) for seed, inst in enumerate(instances)]
    with open(sys.argv[2], "w") as f:
        json.dump(out, f)


if __name__ == "__main__":
    main()
