"""marvin.run_scenario: whole scenario runs from Python, SUMO in this process, into the result
folder `marvin run` writes; a Python policy asked on the environments' observation dict."""

import importlib.util
import json
import subprocess

import numpy as np
import pytest

import marvin
from conftest import ROOT

def nearest_unmapped(obs):
    open_ = obs["action_mask"][:-1].astype(bool)
    return int(np.where(open_, obs["distance"][obs["position"]], np.inf).argmin())


def check_folder(out, summary):
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["status"] == summary["status"]
    assert on_disk["fleet_cost_h"] == summary["fleet_cost_h"]
    for f in ("routes.csv", "routes.geojson", "routes.gpx", "coverage.csv"):
        assert (out / f).is_file(), f


@pytest.mark.parametrize("seed", [None, 7])
def test_greedy_from_python_costs_what_marvin_run_reports(small, marvin_bin, tmp_path, seed):
    extra = [] if seed is None else ["--seed", str(seed)]
    cli_out = tmp_path / "cli"
    subprocess.run(
        [str(marvin_bin), "run", str(small), "--traffic", "sumo", "--policy", "greedy",
         "--out", str(cli_out), "--quiet", *extra],
        check=True, cwd=ROOT, capture_output=True,
    )
    cli = json.loads((cli_out / "summary.json").read_text())
    out = tmp_path / "py"
    s = marvin.run_scenario(small, policy=marvin.policy("greedy"), traffic="sumo", out=out,
                            seed=seed)
    assert s["status"] == "complete" and s["coverage"] == 1.0
    assert s["traffic"] == "sumo" and s["policy"] == "greedy"
    assert s["versions"]["libsumo"] == "1.28.0"
    check_folder(out, s)
    # SUMO is deterministic for the same network, demand and commands: the same run to the bit.
    assert s["fleet_cost_h"] == cli["fleet_cost_h"]
    assert s["makespan_h"] == cli["makespan_h"]
    assert [a["route"] for a in s["agents"]] == [a["route"] for a in cli["agents"]]
    assert s["seed"] == cli["seed"]


def test_a_python_callable_maps_the_region_under_sumo_and_macro(small, tmp_path):
    calls = []

    def policy(obs):
        n = obs["features"].shape[0]
        assert obs["features"].shape == (n, len(marvin.FEATURE_NAMES))
        assert obs["distance"].shape == (n, n) and obs["adjacency"].shape == (n, n)
        assert obs["action_mask"].shape == (n + 1,)
        assert obs["action_mask"][obs["position"]] in (0, 1)
        calls.append(obs.agent)
        return nearest_unmapped(obs)

    for traffic in ("sumo", "macro"):
        calls.clear()
        out = tmp_path / traffic
        s = marvin.run_scenario(small, policy=policy, traffic=traffic, out=out)
        assert s["status"] == "complete", s["statement"]
        assert s["coverage"] == 1.0 and s["traffic"] == traffic
        assert s["policy"] == "policy"  # the function's name
        check_folder(out, s)
        assert set(calls) == {0, 1} and len(calls) >= 10


def test_macro_greedy_matches_the_cli(small, marvin_bin, tmp_path):
    cli_out = tmp_path / "cli"
    subprocess.run(
        [str(marvin_bin), "run", str(small), "--traffic", "macro", "--policy", "greedy",
         "--out", str(cli_out), "--quiet"],
        check=True, cwd=ROOT, capture_output=True,
    )
    cli = json.loads((cli_out / "summary.json").read_text())
    s = marvin.run_scenario(small, policy="greedy", traffic="macro", out=tmp_path / "py")
    assert s["fleet_cost_h"] == cli["fleet_cost_h"] and s["status"] == cli["status"]


def test_an_exception_in_the_policy_aborts_the_run_and_keeps_the_folder(small, tmp_path):
    def policy(obs):
        if obs.decisions >= 5:
            raise KeyError("no such road")
        return nearest_unmapped(obs)

    out = tmp_path / "run"
    with pytest.raises(marvin.RunAbortedError, match="KeyError") as e:
        marvin.run_scenario(small, policy=policy, traffic="sumo", out=out)
    assert isinstance(e.value.__cause__, KeyError)
    assert isinstance(e.value, marvin.MarvinError)
    assert e.value.summary["status"] == "aborted"
    assert "no such road" in e.value.summary["statement"]
    assert 0 < e.value.summary["coverage"] < 1
    assert json.loads((out / "summary.json").read_text())["status"] == "aborted"
    # The simulation was closed: the next run starts.
    s = marvin.run_scenario(small, policy=nearest_unmapped, traffic="sumo", out=out)
    assert s["status"] == "complete"


def test_an_action_outside_the_mask_aborts_the_run(small, tmp_path):
    def policy(obs):
        mapped = np.flatnonzero(obs["action_mask"][:-1] == 0)
        return int(mapped[0]) if len(mapped) else -1

    with pytest.raises(marvin.RunAbortedError, match="action mask forbids") as e:
        marvin.run_scenario(small, policy=policy, traffic="macro", out=tmp_path / "run")
    assert e.value.__cause__ is None and e.value.summary["status"] == "aborted"


def test_a_second_sumo_run_while_one_runs_is_refused(small, tmp_path):
    refused = []

    def policy(obs):
        if not refused:
            with pytest.raises(marvin.MarvinError, match="already going on") as e:
                marvin.run_scenario(small, policy="greedy", traffic="sumo", out=tmp_path / "b")
            refused.append(str(e.value))
        return nearest_unmapped(obs)

    s = marvin.run_scenario(small, policy=policy, traffic="sumo", out=tmp_path / "a")
    assert s["status"] == "complete" and len(refused) == 1
    assert not (tmp_path / "b").exists()


def test_bad_arguments_raise_before_any_run(small, tmp_path):
    with pytest.raises(marvin.MarvinError, match="unknown traffic model"):
        marvin.run_scenario(small, traffic="micro", out=tmp_path / "x")
    with pytest.raises(TypeError, match="policy="):
        marvin.run_scenario(small, policy=42, out=tmp_path / "x")
    with pytest.raises(marvin.MarvinError):
        marvin.run_scenario(tmp_path / "missing.toml", out=tmp_path / "x")
    with pytest.raises(marvin.MarvinError):
        marvin.run_scenario(small, policy="no-such-method", out=tmp_path / "x")
    assert not (tmp_path / "x").exists()


def test_the_sumo_policy_example_maps_krems(tmp_path, capsys):
    spec = importlib.util.spec_from_file_location(
        "sumo_policy", ROOT / "examples" / "python" / "sumo_policy.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    res = mod.main(["--out", str(tmp_path)])
    for name in ("python", "greedy"):
        s = res[name]
        assert s["status"] == "complete" and s["coverage"] == 1.0 and s["traffic"] == "sumo"
        assert (tmp_path / name / "summary.json").is_file()
    assert res["python"]["policy"] == "share_the_city"
    assert res["python"]["segments"] == res["greedy"]["segments"] > 300
    assert "coverage 100.0%" in capsys.readouterr().out
