#!/usr/bin/env bash
# Ranks a training run's kept networks (`marvin train --keep-validated`) on the whole validation
# split, each paired with re-planning on the same episodes: the checkpoint choice that
# models/README.md asks for, on more episodes than training validates on.
#
# usage: scripts/rank-validated.sh RUN_DIR OBJECTIVE [extra `marvin eval` arguments]
# writes RUN_DIR/validated/ranking.md (one line per network: MARVIN minus re-planning). Each
# network's table is kept beside it (epoch-N.eval.md) and reused when the script runs again (a
# run that is still going gets its new networks ranked); delete those to evaluate anew.
set -euo pipefail
run=${1:?usage: rank-validated.sh RUN_DIR OBJECTIVE [eval args]}
objective=${2:?usage: rank-validated.sh RUN_DIR OBJECTIVE [eval args]}
shift 2
marvin=${MARVIN:-target/release/marvin}
dataset=$(sed -n 's/^ *"dataset": "\(.*\)",$/\1/p' "$run/train.json")
agents=$(sed -n 's/^ *"agents": \([0-9]*\),$/\1/p' "$run/train.json")
shopt -s nullglob
files=("$run"/validated/epoch-*.safetensors)
if [ ${#files[@]} -eq 0 ]; then
  echo "rank-validated: $run/validated holds no epoch-*.safetensors (train with --keep-validated)" >&2
  exit 1
fi
out="$run/validated/ranking.md"
tmp="$out.partial"
: > "$tmp"
for f in "${files[@]}"; do
  md="${f%.safetensors}.eval.md"
  [ -s "$md" ] || "$marvin" eval --dataset "$dataset" --split val --agents "$agents" \
    --methods replan --objective "$objective" --seed 3 --weights "$f" --markdown "$md" "$@" >/dev/null
  echo "$(basename "$f" .safetensors): $(grep '^- marvin' "$md" | sed 's/^- marvin: //')" | tee -a "$tmp"
done
mv "$tmp" "$out"
