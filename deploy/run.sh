#!/usr/bin/env bash
# The main job: set up (idempotent), build every binary, run it.
#
#   bash deploy/run.sh [cdp rollouts options...]
#
# Today the main job is `cdp rollouts`: one actor process per environment
# (Nav2D and HalfCheetah) stepping with random actions, and a table of steps/s.
# Options after the script name go to `cdp rollouts` (try --help).
set -euo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo"
bash deploy/setup.sh
cargo build --release --workspace --bins
bin="$(bash deploy/bin-dir.sh)"
exec "$bin/cdp" rollouts "$@"
