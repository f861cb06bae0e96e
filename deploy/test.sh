#!/usr/bin/env bash
# Every test: set up (idempotent), build, run the whole test suite, then the
# benchmarks in their quick form (they print figures; they assert nothing on time),
# built with the release profile and for the whole workspace so nothing is
# compiled twice (`-p PACKAGE` would resolve the dependencies' features for
# that package alone and rebuild them: 7 minutes on 2 cores).
#
#   bash deploy/test.sh
#
# The first run on a fresh machine downloads about 0.7 GB of wheels and
# builds libtorch's C++ wrapper (a few minutes on 2 cores); later runs reuse
# both from ~/.cache/cdp.
set -euo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo"
command -v cargo >/dev/null || { echo "test.sh: cargo is not on PATH (install Rust with rustup)" >&2; exit 1; }
bash deploy/setup.sh
cargo build --release --workspace --all-targets
# The browser test drives the web labeler in Debian's chromium (installed here if missing).
bash deploy/browser.sh
cargo test --release --workspace
cargo bench --profile release --workspace --bench envs -- --quick
# The PyTorch-eager column of the SAC benchmark appears after `deploy/setup.sh --torch-python`.
cargo bench --profile release --workspace --bench sac -- --quick
# The whole learner step per phase against the updates that phase must make, alone.
cargo bench --profile release --workspace --bench step -- --quick
# SAC updates under libgomp's wait settings and on one thread, on free cores and beside a busy process.
cargo bench --profile release --workspace --bench omp_wait -- --quick
# iceoryx2 against memcpy, 1/2/4 actor processes against one process, the learner and the recorder beside actors.
cargo bench --profile release --workspace --bench runtime -- --quick
# The web labeler: an answer on the page to the learner.
cargo bench --profile release --workspace --bench labeler -- --quick
# Shared memory against the Zenoh bridge to another "host" (a private mount namespace, loopback TCP).
cargo bench --profile release --workspace --bench hosts -- --quick
