#!/usr/bin/env bash
# Set-up of the browser test (tests/browser.rs): Debian's chromium and
# chromium-driver. Quick when both are there already; otherwise installs them
# with apt-get (as root, or through sudo without a password).
#
#   bash deploy/browser.sh
set -euo pipefail
if command -v chromium >/dev/null && command -v chromedriver >/dev/null; then
    exit 0
fi
if [ "$(id -u)" = 0 ]; then
    as_root=()
elif command -v sudo >/dev/null && sudo -n true 2>/dev/null; then
    as_root=(sudo -n)
else
    echo "browser.sh: the browser test needs chromium and chromedriver; install them as root: apt-get install chromium chromium-driver" >&2
    exit 1
fi
command -v apt-get >/dev/null || { echo "browser.sh: no apt-get here; install chromium and chromedriver (the same version) and put both on PATH" >&2; exit 1; }
echo "browser.sh: installing chromium and chromium-driver from Debian (about 100 MB)" >&2
"${as_root[@]}" apt-get update -qq
"${as_root[@]}" env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends chromium chromium-driver >/dev/null
chromium --version >&2
chromedriver --version >&2
