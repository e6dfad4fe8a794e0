"""The training example (examples/python/train_policy.py) runs at tiny size, learns weights,
and its policy plays every test episode through marvin.evaluate beside the baselines."""

import importlib.util
import json

import numpy as np

from conftest import ROOT


def test_train_policy_example_runs_small(dataset, tmp_path, capsys):
    spec = importlib.util.spec_from_file_location(
        "train_policy", ROOT / "examples" / "python" / "train_policy.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    out = tmp_path / "result.json"
    res = mod.main(["--dataset", str(dataset), "--iterations", "4", "--n-envs", "4",
                    "--steps", "16", "--json", str(out)])
    assert json.loads(out.read_text())["test"] == res["test"]
    assert len(res["curve"]) == 4
    assert any(c is not None and c > 0 for c in res["curve"])
    assert np.abs(res["weights"]).sum() > 0  # the gradient steps moved the weights
    assert set(res["test"]) == {"reinforce-linear", "greedy", "replan"}
    counts = {len(c) for c in res["test_costs"].values()}
    assert counts == {10}  # every test episode (one per test graph), each policy
    assert all(c > 0 for costs in res["test_costs"].values() for c in costs)
    assert "mean cost" in capsys.readouterr().out
