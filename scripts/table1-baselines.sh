#!/usr/bin/env bash
# Regenerates docs/table1-baselines.md: the baselines of Table 1 (the oracle, random, greedy, the
# paper's round-based re-planner and ours) under each objective on the test city's test split,
# one `marvin eval` per objective and setting. Run from the repository root; builds the release
# binary and the default dataset (data/default) where they are missing.
set -euo pipefail

out=docs/table1-baselines.md
methods=oracle,random,greedy,replan-rounds,replan
# The round-based planner's waits are free, as in the paper's protocol, so it has no makespan.
makespan_methods=oracle,random,greedy,replan
cargo build --release --quiet
marvin=target/release/marvin
[ -f data/default/manifest.json ] || "$marvin" dataset generate --out data/default --quiet
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

machine="$(nproc)-core $(uname -m), $(awk '/MemTotal/ {printf "%.0f GiB", $2 / 1048576}' /proc/meminfo)"
{
    cat <<EOF
# Table 1 baselines under each objective (test city Baltimore)

Generated with \`scripts/table1-baselines.sh\`: \`marvin dataset generate --out data/default\` (seed 0)
and, per objective and setting, \`marvin eval --dataset data/default --objective O --max-size N --agents L
--methods $methods\` (without \`replan-rounds\` under \`makespan\`; seed 0, macroscopic traffic, passes uniform 1–3, one episode per test graph: 300 per
setting), release build, on a $machine machine, one evaluation at a time. The costs are deterministic; the
runtimes depend on what else the machine runs.

\`replan-rounds\` is the paper's LKH3 baseline as the paper describes it: tours covering every unmapped
segment once, a new plan only when the whole plan is driven (a vehicle whose share is done waits, at no
cost, for the others). \`replan\` is ours: the same tours, planned again as soon as one vehicle has driven
its share. Both plan from where the vehicles are back to their homes, over free-flow times. As in the
paper's protocol a vehicle's cost is its driving: the waits of \`replan-rounds\` count neither in its
time nor in its makespan column, and it is not run under \`makespan\`, where they would have to.

\`cost\` is the cost under the objective in force (fleet-hours for \`paper\` and \`fleet-hours\`, the makespan
for \`makespan\`); \`idle\` counts the episodes in which some vehicle never left home.
EOF
    for objective in paper fleet-hours makespan; do
        printf '\n## Objective `%s`\n' "$objective"
        m=$methods
        [ "$objective" = makespan ] && m=$makespan_methods
        for setting in "25 1" "25 2" "50 2" "100 5"; do
            read -r n l <<<"$setting"
            "$marvin" eval --dataset data/default --objective "$objective" --max-size "$n" \
                --agents "$l" --methods "$m" --quiet --markdown "$tmp/t.md" >/dev/null
            printf '\n'
            cat "$tmp/t.md"
        done
    done
} >"$tmp/out.md"
mv "$tmp/out.md" "$out"
echo "wrote $out"
