#!/usr/bin/env bash
# Creates <repo>/.venv (or $MARVIN_VENV) with the SUMO packages pinned in bridge/requirements.txt
# (and PyVRP, which the solver tests compare against, and Ray, the engine of `marvin sweep
# --engine ray`, with Tune).
# Then installs the Python package of python/ (`pip install ./python`) with its pinned
# dependencies and pytest, built with the workspace's dev profile (dependencies optimised, as the
# tests build them), so that it shares the test build's artifacts; set MATURIN_PEP517_ARGS to
# build it otherwise (`MATURIN_PEP517_ARGS="--release"`; a plain `pip install ./python` builds
# release).
# Idempotent: does nothing when the venv already holds exactly the pinned versions and a package
# built from the current sources.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${MARVIN_VENV:-.venv}"
PY="${PYTHON:-python3}"
REQ=bridge/requirements.txt
want=$(grep -E '^libsumo==' "$REQ" | cut -d= -f3)
want_vrp=$(grep -E '^pyvrp==' "$REQ" | cut -d= -f3)
want_ray=$(grep -E '^ray(\[tune\])?==' "$REQ" | cut -d= -f3)

check='import importlib.metadata as m, sys
ok = all(m.version(p) == sys.argv[1] for p in ("eclipse-sumo", "libsumo"))
ok = ok and m.version("pyvrp") == sys.argv[2] and m.version("ray") == sys.argv[3]
import libsumo, pyvrp, ray, ray.tune
sys.exit(0 if ok else 1)'
if [ -x "$VENV/bin/python" ] && "$VENV/bin/python" -c "$check" "$want" "$want_vrp" "$want_ray" 2>/dev/null; then
  echo "setup-sumo: $VENV already has eclipse-sumo and libsumo $want, pyvrp $want_vrp, ray $want_ray"
else
  echo "setup-sumo: creating $VENV with $PY ($("$PY" --version 2>&1))"
  "$PY" -m venv "$VENV"
  "$VENV/bin/python" -m pip install --disable-pip-version-check --progress-bar on -r "$REQ"
  "$VENV/bin/python" -c "$check" "$want" "$want_vrp" "$want_ray"
  "$VENV/bin/python" -c 'import sumo; print("setup-sumo: SUMO_HOME =", sumo.SUMO_HOME)'
fi

# The Python package, rebuilt whenever the sources it is built from change (the stamp is their
# git object ids, uncommitted edits included).
stamp="$VENV/.marvin-python-stamp"
sources=$( (git ls-files -s -- python crates Cargo.toml Cargo.lock; git diff -- python crates Cargo.toml Cargo.lock) | cksum)
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$sources" ] && "$VENV/bin/python" -c 'import marvin._marvin' 2>/dev/null; then
  echo "setup-sumo: $VENV already has the marvin Python package of these sources"
  exit 0
fi
echo "setup-sumo: building and installing the marvin Python package (./python)"
start=$SECONDS
"$VENV/bin/python" -m pip install --disable-pip-version-check -r "$REQ"
MATURIN_PEP517_ARGS="${MATURIN_PEP517_ARGS:---profile dev}" \
  "$VENV/bin/python" -m pip install --disable-pip-version-check --force-reinstall --no-deps ./python
"$VENV/bin/python" -c 'import marvin; print("setup-sumo: marvin", marvin.__file__)'
echo "$sources" > "$stamp"
echo "setup-sumo: marvin Python package built in $((SECONDS - start)) s"
