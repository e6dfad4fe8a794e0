"""Ray driver of `marvin sweep --engine ray`: every cell of the plan a Ray task.

Each task runs `marvin sweep-cell DIR` on whichever node Ray picks: the same command the local
engine runs, so both engines give the same results. A task whose process fails or dies (kill -9,
a lost node) is retried up to the plan's `retries`; after that the cell is recorded in its
folder's failed.json with the tail of its stderr. Cells that already hold done.json are skipped.

Every node needs the same checkout (the marvin binary at the plan's path) and sees the sweep's
output folder at the same path (a shared folder).

    python scripts/ray_sweep.py OUT/plan.json [--address HOST:PORT]
"""

import argparse
import json
import os
import subprocess
import sys
import time

import ray


def tail(text, lines=3):
    kept = [line for line in text.splitlines() if line.strip()]
    return "\n".join(kept[-lines:])


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("plan")
    parser.add_argument("--address")
    args = parser.parse_args()
    with open(args.plan) as f:
        plan = json.load(f)

    if args.address:
        ray.init(address=args.address, log_to_driver=False)
    else:
        ray.init(num_cpus=plan.get("local_cpus"), include_dashboard=False, log_to_driver=False)

    @ray.remote(
        num_cpus=plan["num_cpus"],
        num_gpus=plan["num_gpus"],
        max_retries=plan["retries"],
        retry_exceptions=True,
    )
    def run_cell(exe, cell_dir):
        r = subprocess.run([exe, "sweep-cell", cell_dir], capture_output=True, text=True)
        if r.returncode != 0:
            raise RuntimeError(tail(r.stderr) or f"exit status {r.returncode}")
        return os.uname().nodename

    todo = [c for c in plan["cells"] if not os.path.exists(os.path.join(c["dir"], "done.json"))]
    t0 = time.time()
    pending = {run_cell.remote(plan["exe"], c["dir"]): c for c in todo}
    failed = 0
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        for ref in ready:
            cell = pending.pop(ref)
            try:
                node = ray.get(ref)
                print(f"cell {cell['id']} done on {node} ({time.time() - t0:.1f} s)", flush=True)
            except Exception as e:  # the task's last attempt failed
                failed += 1
                with open(os.path.join(cell["dir"], "cell.json")) as f:
                    described = json.load(f)
                record = {
                    "cell": described,
                    "attempts": plan["retries"] + 1,
                    "stderr_tail": tail(str(getattr(e, "cause", e) or e)),
                }
                path = os.path.join(cell["dir"], "failed.json")
                with open(path + ".tmp", "w") as f:
                    json.dump(record, f, indent=2)
                os.replace(path + ".tmp", path)
                print(f"cell {cell['id']} failed: {record['stderr_tail']}", file=sys.stderr, flush=True)
    ray.shutdown()
    print(f"{len(todo)} cells run, {failed} failed, {time.time() - t0:.1f} s", flush=True)


if __name__ == "__main__":
    main()
