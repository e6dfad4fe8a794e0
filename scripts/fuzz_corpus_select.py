#!/usr/bin/env python3
"""Greedy maximum-coverage choice of a fuzz target's committed corpus (see fuzz/README.md).

Reads a control file written by `TARGET -set_cover_merge=1 -merge_control_file=FILE` (run from
fuzz/, which lists every input's coverage features), then picks inputs one by one, each time
the one adding the most features not yet reached (ties: the first path), until BUDGET inputs
are picked or nothing new is left.

usage: fuzz_corpus_select.py CONTROL_FILE BUDGET [SEED_DIR]
Prints a JSON summary; writes the chosen corpus paths (one a line) to CONTROL_FILE.keep.
Inputs under SEED_DIR are always kept (they are committed anyway) and count as covered first.
"""
import json, sys
ctl, budget = sys.argv[1], int(sys.argv[2])
seed_dir = sys.argv[3] if len(sys.argv) > 3 else None
lines = open(ctl, encoding="utf-8", errors="replace").read().split("\n")
n = int(lines[0]); files = lines[2:2 + n]
ft = {}
for l in lines[2 + n:]:
    if l.startswith("FT "):
        p = l.split(); ft[int(p[1])] = set(map(int, p[2:]))
full = set().union(*ft.values()) if ft else set()
seeds = [i for i, f in enumerate(files) if seed_dir and f.startswith(seed_dir)]
cand = [i for i, f in enumerate(files) if not (seed_dir and f.startswith(seed_dir))]
covered = set().union(*(ft.get(i, set()) for i in seeds)) if seeds else set()
seed_cov = len(covered)
chosen, curve = [], []
remaining = set(cand)
while len(chosen) < budget and remaining:
    # ties go to the first path in order, so the choice is deterministic
    gains = {i: len(ft.get(i, set()) - covered) for i in remaining}
    g = max(gains.values())
    if g == 0:
        break
    best = min((i for i in remaining if gains[i] == g), key=lambda i: files[i])
    chosen.append(best); remaining.discard(best); covered |= ft.get(best, set())
    curve.append(len(covered))
open(ctl + ".keep", "w").write("".join(files[i] + "\n" for i in sorted(chosen, key=lambda i: files[i])))
print(json.dumps({"inputs": len(cand), "seeds": len(seeds), "full_features": len(full),
                  "seed_features": seed_cov, "kept": len(chosen), "kept_features": len(covered),
                  "curve": {k: curve[k - 1] for k in (10, 25, 50, 100, 150, 200, 250, 300) if k <= len(curve)}}))
