#!/usr/bin/env bash
# The digest of what a seeded run computes: `cdp-learner train` on each
# configuration given (default: the CI, smoke and HalfCheetah smoke configs),
# its eval.json without the wall clock, canonical JSON, sha256. A change
# that should not change behaviour (a refactor) keeps every digest; compare
# against docs/dev/refactor.md, on the machine the digests there came from
# (another CPU may round matmuls otherwise).
#
#   bash deploy/run_digest.sh [CONFIG ...]
set -euo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo"
configs=("$@")
[ ${#configs[@]} -gt 0 ] || configs=(configs/nav2d_ci.toml configs/nav2d_smoke.toml configs/half_cheetah_smoke.toml)
bin=$(bash deploy/bin-dir.sh)
python=${CDP_PYTHON:-$HOME/.cache/cdp/venv/bin/python}
[ -x "$python" ] || python=python3
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
for c in "${configs[@]}"; do
    [ -f "$c" ] || { echo "run_digest.sh: no configuration $c" >&2; exit 2; }
    out="$tmp/$(basename "$c" .toml)"
    "$bin/cdp-learner" train --config "$c" --out "$out" >/dev/null 2>"$out.log" || { echo "run_digest.sh: $c failed; its log:" >&2; tail -n 20 "$out.log" >&2; exit 1; }
    digest=$("$python" -c 'import hashlib, json, sys
d = json.load(open(sys.argv[1]))
d.pop("wall_seconds", None)
print(hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest())' "$out/eval.json")
    echo "$digest  $c"
done
