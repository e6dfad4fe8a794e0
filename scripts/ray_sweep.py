"""Ray driver of `marvin sweep --engine ray`: every cell of the plan a Ray task.

Each task runs `marvin sweep-cell DIR` on whichever node Ray picks: the same command the local
engine runs, so both engines give the same results. A task whose process fails or dies (kill -9,
a lost node) is retried up to the plan's `retries`; after that the cell is recorded in its
folder's failed.json with the tail of its stderr. A cell whose command refused its arguments
(`marvin sweep-cell` exits with 2) is not retried: it would fail the same way. Cells that
already hold done.json are skipped, and a cell that finished after all is never recorded failed.

A training sweep with a `[scheduler]` runs under Ray Tune instead: each cell is a trial whose
function runs the same `marvin sweep-cell DIR`, tails the cell's `out/metrics.csv` and reports
every validation point to Tune as it is written, so that the asynchronous successive-halving
scheduler (ASHA) can stop a trial whose validation cost is not in the best 1 / reduction_factor
of those that reached the same epoch. Stopping a trial ends its actor, and with it the cell's
processes (each dies with its parent). A stopped cell is then recorded by
`marvin sweep-cell DIR --stopped-early` on the node it ran on: its best validation point so
far, in a done.json marked `stopped_early`, so that `--resume` skips it.

Every node needs the same checkout (the marvin binary at the plan's path) and sees the sweep's
output folder at the same path (a shared folder).

    python scripts/ray_sweep.py OUT/plan.json [--address HOST:PORT]
"""

import argparse
import ctypes
import json
import os
import signal
import subprocess
import sys
import tempfile
import time

import ray
from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy


def tail(text, lines=3):
    kept = [line for line in text.splitlines() if line.strip()]
    return "\n".join(kept[-lines:])


def die_with_parent():
    """In the child, before exec: SIGKILL when the thread that started it ends (prctl
    PR_SET_PDEATHSIG), so that a trial Tune stops does not leave its cell running."""
    ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)


# `marvin sweep-cell`'s exit status when the cell's command refused its arguments.
EXIT_USAGE = 2


class CellFailed(RuntimeError):
    """An attempt that failed in a way another attempt may not (a crash, a kill): retried."""


class CellRefused(RuntimeError):
    """The cell's command refused its arguments: never retried."""


def cell_error(returncode, stderr):
    kind = CellRefused if returncode == EXIT_USAGE else CellFailed
    return kind(tail(stderr) or f"exit status {returncode}")


def attempts_made(cell_dir):
    """Attempts at the cell so far, by every sweep that ran it (its stderr-<k>.log files), the
    numbering `marvin sweep-cell` uses."""
    k = 0
    while os.path.exists(os.path.join(cell_dir, f"stderr-{k + 1}.log")):
        k += 1
    return max(k, 1)


def write_failed(cell_dir, stderr_tail):
    """The cell's failed.json (atomically), as the Rust engine writes it; nothing for a cell
    that finished after all (a cell is done or failed, never both)."""
    if os.path.exists(os.path.join(cell_dir, "done.json")):
        return
    with open(os.path.join(cell_dir, "cell.json")) as f:
        described = json.load(f)
    record = {"cell": described, "attempts": attempts_made(cell_dir), "stderr_tail": stderr_tail}
    path = os.path.join(cell_dir, "failed.json")
    with open(path + ".tmp", "w") as f:
        json.dump(record, f, indent=2)
    os.replace(path + ".tmp", path)


def validation_rows(path, consumed):
    """The complete rows of a training run's metrics.csv after the first `consumed`, as
    dictionaries of numbers; a row still being written (no newline yet) is left for later."""
    try:
        with open(path) as f:
            text = f.read()
    except FileNotFoundError:
        return [], consumed
    lines = text.split("\n")[:-1]  # the last piece has no newline yet
    if not lines:
        return [], consumed
    header = lines[0].split(",")
    rows = []
    for line in lines[1 + consumed :]:
        row = {}
        for key, value in zip(header, line.split(",")):
            try:
                row[key] = float(value)
            except ValueError:
                pass
        rows.append(row)
    return rows, len(lines) - 1


def run_tune(plan):
    """A training sweep under Ray Tune with the plan's early-stopping scheduler."""
    from ray import tune
    from ray.tune.schedulers import ASHAScheduler

    sched = plan["scheduler"]
    metric, exe = plan["metric"], plan["exe"]

    def trainable(config):
        cell_dir = config["cell"]
        metrics_csv = os.path.join(cell_dir, "out", "metrics.csv")
        node = ray.get_runtime_context().get_node_id()
        t0 = time.time()
        with tempfile.TemporaryFile(mode="w+") as err:
            proc = subprocess.Popen(
                [exe, "sweep-cell", cell_dir],
                stdout=subprocess.DEVNULL,
                stderr=err,
                preexec_fn=die_with_parent,
            )
            consumed = 0
            while True:
                rc = proc.poll()
                rows, consumed = validation_rows(metrics_csv, consumed)
                for row in rows:
                    # The last epoch is not reported: the cell ends by itself there, and writes
                    # its own complete marker.
                    if metric in row and row.get("epoch", 0) < sched["max_t"]:
                        tune.report({**row, "node_id": node, "wall_s": time.time() - t0})
                if rc is not None:
                    break
                time.sleep(0.5)
            if rc != 0:
                err.seek(0)
                raise cell_error(rc, err.read())

    asha = ASHAScheduler(
        time_attr="epoch",
        max_t=sched["max_t"],
        grace_period=sched["grace_period"],
        reduction_factor=sched["reduction_factor"],
        # A trial that survives every rung runs to its own end instead of being stopped at
        # max_t, so that the cell writes its final files.
        stop_last_trials=False,
    )
    todo = [c for c in plan["cells"] if not os.path.exists(os.path.join(c["dir"], "done.json"))]
    if not todo:
        return 0, 0
    resources = {"cpu": plan["num_cpus"], "gpu": plan["num_gpus"]}
    tuner = tune.Tuner(
        tune.with_resources(trainable, resources),
        param_space={"cell": tune.grid_search([c["dir"] for c in todo])},
        tune_config=tune.TuneConfig(metric=metric, mode=plan["mode"], scheduler=asha),
        run_config=tune.RunConfig(
            name=f"tune-{int(time.time())}",
            storage_path=os.path.join(plan["out"], "tune"),
            failure_config=tune.FailureConfig(max_failures=plan["retries"]),
            verbose=0,
        ),
    )
    grid = tuner.fit()

    @ray.remote(num_cpus=0)
    def finish_stopped(cell_dir, wall_s):
        r = subprocess.run(
            [exe, "sweep-cell", cell_dir, "--stopped-early", "--wall-s", str(wall_s)],
            capture_output=True,
            text=True,
        )
        if r.returncode != 0:
            raise RuntimeError(tail(r.stderr) or f"exit status {r.returncode}")
        return r.stdout.strip()

    failed, finishing = 0, []
    for result in grid:
        cell_dir = result.config["cell"]
        if os.path.exists(os.path.join(cell_dir, "done.json")):
            continue
        if result.error is not None:
            failed += 1
            write_failed(cell_dir, tail(str(result.error)))
            continue
        node = (result.metrics or {}).get("node_id")
        strategy = (
            NodeAffinitySchedulingStrategy(node, soft=True)
            if node
            else "DEFAULT"
        )
        wall_s = (result.metrics or {}).get("wall_s", 0.0)
        finishing.append(
            finish_stopped.options(scheduling_strategy=strategy).remote(cell_dir, wall_s)
        )
    for line in ray.get(finishing):
        print(line, flush=True)
    return len(todo), failed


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
        retry_exceptions=[CellFailed],
    )
    def run_cell(exe, cell_dir):
        r = subprocess.run([exe, "sweep-cell", cell_dir], capture_output=True, text=True)
        if r.returncode != 0:
            raise cell_error(r.returncode, r.stderr)
        return os.uname().nodename

    if plan.get("scheduler"):
        t0 = time.time()
        ran, failed = run_tune(plan)
        ray.shutdown()
        print(f"{ran} trials run, {failed} failed, {time.time() - t0:.1f} s", flush=True)
        return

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
                why = tail(str(getattr(e, "cause", e) or e))
                write_failed(cell["dir"], why)
                print(f"cell {cell['id']} failed: {why}", file=sys.stderr, flush=True)
    ray.shutdown()
    print(f"{len(todo)} cells run, {failed} failed, {time.time() - t0:.1f} s", flush=True)


if __name__ == "__main__":
    main()
