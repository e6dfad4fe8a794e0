"""The example script runs at small size."""

import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[2]


def test_random_and_greedy_example(dataset):
    out = subprocess.run(
        [sys.executable, str(ROOT / "examples" / "python" / "random_and_greedy.py"),
         "--dataset", str(dataset), "--episodes", "2"],
        check=True, capture_output=True, text=True,
    )
    assert "random" in out.stdout and "greedy" in out.stdout
