#!/usr/bin/env bash
# Nav2D CDP trained from the web labeler alone: the oracle run's command with
# --labeler human, answered on the page by deploy/scripted_person.py (who
# judges the drawn paths by where they end and how near they come to the goal,
# with a person's errors: misjudged lengths, close pairs called equal, some skipped).
#
#   bash deploy/human_acceptance.sh [OUT]     (default runs/acceptance/nav2d_human)
set -euo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo"
out=${1:-runs/acceptance/nav2d_human}
bash deploy/setup.sh
cargo build --release --workspace --bins
bind=127.0.0.1:8765
mkdir -p "$out"
"$(bash deploy/bin-dir.sh)/cdp" run --config configs/nav2d.toml --labeler human --labeler-bind "$bind" --out "$out" --progress-every 60 &
run=$!
python3 deploy/scripted_person.py --url "http://$bind/" --goal 0.75 0.75 &
person=$!
wait "$run"
kill "$person" 2>/dev/null || true
"$(bash deploy/bin-dir.sh)/cdp-learner" report "$out/eval.json"
