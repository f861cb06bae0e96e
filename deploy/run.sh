#!/usr/bin/env bash
# The main job: set up (idempotent), build every binary, run CDP on Nav2D with
# every process (learner, oracle labeler, 2 actors) and print its evaluation.
#
#   bash deploy/run.sh [cdp run options...]
#
# Defaults: configs/nav2d.toml (the reference settings, goal top right, beta 0.75,
# K = 10), output in runs/nav2d/ (eval.json, runtime.json, processes.json,
# config.toml, logs/). Options after the script name go to `cdp run` and
# override these (try --help), e.g. --actors 4 or --set seed=3.
set -euo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo"
bash deploy/setup.sh
cargo build --release --workspace --bins
bin="$(bash deploy/bin-dir.sh)"
exec "$bin/cdp" run --config configs/nav2d.toml --out runs/nav2d "$@"
