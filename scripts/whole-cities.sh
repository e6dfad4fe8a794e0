#!/usr/bin/env bash
# The whole cities with re-planning and the rollout planner (docs/sumo-results.md, "The rollout
# planner on the whole cities"): Monaco, Bayreuth and a whole-city region of a city marvin ships
# no scenario for (Baltimore, 1,753 segments, 8 vehicles), under `paper` and `makespan`, in SUMO
# and in the macroscopic model, seeds 1-3, two runs at a time. Each bench writes
# runs/cities-<objective>-<traffic>/results.{md,csv,json,png}; a rerun keeps the cells that
# finished on the same inputs. Run from the repository root.
set -euo pipefail

cargo build --release --quiet
marvin=target/release/marvin

# The foreign region: the 1,600 segments nearest the centre of Baltimore (the strongly connected
# part holds 1,753), eight vehicles at random starts, one to three passes per street.
mkdir -p runs/foreign
"$marvin" scenario new networks/baltimore.osm.pbf --centre -76.61,39.29 --segments 1600 \
    --fleet 8 --passes uniform:3 --name baltimore --out runs/foreign/baltimore.toml --force --quiet
# Eight hours to map it, and the background demand it carries for that long on seeds 1-3:
# `marvin sumo calibrate runs/foreign/baltimore.toml --seeds 1,2,3` found 3.5 vehicles/h per
# lane-km, 653 vehicles/h (4.2 fills up on seed 1).
sed -i -e 's/^demand = .*/demand = 653/' -e 's/^max_time_s = .*/max_time_s = 28800/' \
    runs/foreign/baltimore.toml

for objective in paper makespan; do
    for traffic in sumo macro; do
        "$marvin" bench scenarios \
            --scenarios scenarios/monaco.toml scenarios/bayreuth.toml runs/foreign/baltimore.toml \
            --policies replan,rollout --traffic "$traffic" --seeds 1,2,3 --jobs 2 \
            --objective "$objective" --out "runs/cities-$objective-$traffic"
    done
done
