#!/usr/bin/env bash
# Print the folder that holds the release binaries (cdp, cdp-actor, ...),
# wherever deploy/setup.sh put cargo's target dir.
set -euo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo"
dir=$(cargo metadata --format-version 1 --no-deps | python3 -c 'import json,sys; print(json.load(sys.stdin)["target_directory"])')
echo "$dir/release"
