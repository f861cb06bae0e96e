#!/usr/bin/env bash
# Set up everything cdp needs to build and run, from package registries only.
#
#   deploy/setup.sh           CPU libtorch (about 0.5 GB) + MuJoCo + the Python reference env
#   deploy/setup.sh --cuda    additionally the full CUDA 13 build of PyTorch (about 4.9 GB);
#                             the learner then links libtorch_cuda
#   deploy/setup.sh --torch-python
#                             also install that full PyTorch as a Python package (for the
#                             SAC benchmark's PyTorch-eager baseline); the build stays CPU
#   deploy/setup.sh --sb3     --torch-python plus Stable-Baselines3 and Gymnasium's MuJoCo
#                             HalfCheetah-v5 beside it (the end-to-end SAC comparison)
#
# Idempotent: every step leaves a stamp keyed by the hash of its inputs and is
# skipped when the stamp matches, so a second run takes a second or two.
# Everything lands under $CDP_CACHE (default ~/.cache/cdp), outside the clone,
# so a second clone on the same machine reuses the downloads and the build.
# The only file written into the clone is .cargo/config.toml (git-ignored),
# which tells cargo where libtorch, MuJoCo, the assets and the Python are.
set -euo pipefail

usage() {
    sed -n '2,16p' "$0" | sed 's/^# \{0,1\}//'
    cat <<'EOF'

Environment:
  CDP_CACHE     where downloads, the Python venvs and the cargo target dir live
                (default: ~/.cache/cdp)
  CDP_PYTHON    the CPython 3.11 used to create the venvs (default: python3)
EOF
}

cuda=0
torch_python=0
sb3=0
for arg in "$@"; do
    case "$arg" in
        --cuda) cuda=1 ;;
        --torch-python) torch_python=1 ;;
        --sb3) torch_python=1; sb3=1 ;;
        -h|--help) usage; exit 0 ;;
        *) echo "setup.sh: unknown argument '$arg' (try --help)" >&2; exit 2 ;;
    esac
done

repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
req="$repo/deploy/requirements"
cache=${CDP_CACHE:-$HOME/.cache/cdp}
python=${CDP_PYTHON:-python3}
mkdir -p "$cache"
cache=$(cd "$cache" && pwd)

say() { printf '[setup] %s\n' "$*" >&2; }
die() { printf '[setup] error: %s\n' "$*" >&2; exit 1; }

# stamp_ok NAME KEY: true when step NAME already ran with inputs KEY.
stamp_ok() { [ -f "$cache/stamps/$1" ] && [ "$(cat "$cache/stamps/$1")" = "$2" ]; }
stamp_set() { mkdir -p "$cache/stamps"; printf '%s' "$2" >"$cache/stamps/$1"; }
key_of() { cat "$@" "$0" | sha256sum | cut -d' ' -f1; }

command -v "$python" >/dev/null || die "no '$python' on PATH (set CDP_PYTHON to a CPython 3.11)"
pyver=$("$python" -c 'import sys; print("%d.%d" % sys.version_info[:2])')
[ "$pyver" = "3.11" ] || die "the pinned wheels are for CPython 3.11; '$python' is $pyver (set CDP_PYTHON)"
[ "$(uname -m)" = "x86_64" ] || die "the pinned wheels are for x86_64 Linux; this machine is $(uname -m)"

# 1. The Python reference environment: MuJoCo's bindings and Gymnasium. The
#    tests drive Gymnasium's HalfCheetah-v5 from it; its mujoco wheel also
#    carries the libmujoco.so the Rust side links.
venv="$cache/venv"
key=$(key_of "$req/python.txt")
if ! stamp_ok venv "$key"; then
    say "creating the Python reference environment in $venv"
    rm -rf "$venv"
    "$python" -m venv "$venv"
    "$venv/bin/python" -m pip install --quiet --disable-pip-version-check \
        --require-hashes --no-deps -r "$req/python.txt"
    stamp_set venv "$key"
fi
site=$("$venv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')

# 2. MuJoCo 3.17.0: the shared library from the mujoco wheel, in a folder of
#    its own with the unversioned name the linker looks for.
mujoco="$cache/mujoco-3.17.0"
key=$(key_of "$req/python.txt")
if ! stamp_ok mujoco "$key"; then
    say "installing libmujoco.so.3.17.0 into $mujoco"
    rm -rf "$mujoco"; mkdir -p "$mujoco"
    cp "$site/mujoco/libmujoco.so.3.17.0" "$mujoco/"
    ln -s libmujoco.so.3.17.0 "$mujoco/libmujoco.so"
    stamp_set mujoco "$key"
fi

# 3. Assets: Gymnasium's HalfCheetah-v5 model, taken from the wheel (not copied into the repo).
assets="$cache/assets"
if ! stamp_ok assets "$key"; then
    say "taking half_cheetah.xml (gymnasium wheel) and a font (mujoco wheel) into $assets"
    rm -rf "$assets"; mkdir -p "$assets"
    cp "$site/gymnasium/envs/mujoco/assets/half_cheetah.xml" "$assets/"
    # The font of `cdp plot`'s figures (SIL Open Font License), from the pinned mujoco wheel.
    cp "$site/mujoco/experimental/studio/assets/AtkinsonHyperlegibleMono-Regular.ttf" "$assets/plot-font.ttf"
    stamp_set assets "$key"
fi

# 4. libtorch 2.13.0 (what tch 0.26 expects).
# The whole CUDA build of torch, as pip installs it (for --cuda and --torch-python).
tvenv="$cache/venv-torch-cuda"
install_full_torch() {
    local key
    key=$(key_of "$req/torch-cuda.txt")
    if ! stamp_ok torch-cuda "$key"; then
        say "installing the full CUDA build of torch 2.13.0 into $tvenv (about 4.9 GB)"
        rm -rf "$tvenv"
        "$python" -m venv "$tvenv"
        "$tvenv/bin/python" -m pip install --quiet --disable-pip-version-check \
            --require-hashes --no-deps -r "$req/torch-cuda.txt"
        stamp_set torch-cuda "$key"
    fi
}
if [ "$torch_python" = 1 ]; then
    install_full_torch
    say "PyTorch for Python: $tvenv/bin/python"
fi
if [ "$sb3" = 1 ]; then
    key=$(key_of "$req/torch-cuda.txt" "$req/sb3.txt")
    if ! stamp_ok sb3 "$key"; then
        say "installing Stable-Baselines3 and Gymnasium MuJoCo into $tvenv"
        "$tvenv/bin/python" -m pip install --quiet --disable-pip-version-check \
            --require-hashes --no-deps -r "$req/sb3.txt"
        stamp_set sb3 "$key"
    fi
    say "Stable-Baselines3: $tvenv/bin/python"
fi
if [ "$cuda" = 1 ]; then
    # libtorch is the torch package folder of the full install.
    install_full_torch
    libtorch=$("$tvenv/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')/torch
else
    # Only the CPU libraries of the wheel, plus the two CUDA runtime libraries
    # libtorch_cpu.so lists as NEEDED (it never calls into them without a GPU).
    libtorch="$cache/libtorch-2.13.0-cpu"
    key=$(key_of "$req/libtorch-cpu.txt")
    if ! stamp_ok libtorch-cpu "$key"; then
        say "downloading the torch 2.13.0 wheel and extracting CPU libtorch into $libtorch"
        wheels="$cache/wheels"
        mkdir -p "$wheels"
        "$venv/bin/python" -m pip download --quiet --disable-pip-version-check \
            --require-hashes --no-deps -r "$req/libtorch-cpu.txt" -d "$wheels"
        rm -rf "$libtorch"; mkdir -p "$libtorch/lib"
        "$venv/bin/python" - "$wheels" "$libtorch" <<'PY'
import glob, os, shutil, sys, zipfile
wheels, out = sys.argv[1], sys.argv[2]
def one(pattern):
    found = glob.glob(os.path.join(wheels, pattern))
    if len(found) != 1:
        sys.exit(f"expected one wheel matching {pattern} in {wheels}, found {found}")
    return zipfile.ZipFile(found[0])
def take(zf, member, dest):
    with zf.open(member) as src, open(dest, "wb") as dst:
        shutil.copyfileobj(src, dst)
torch = one("torch-2.13.0-*.whl")
for lib in ["libtorch_cpu.so", "libc10.so", "libgomp.so.1", "libtorch.so"]:
    take(torch, f"torch/lib/{lib}", os.path.join(out, "lib", lib))
for name in torch.namelist():
    if name.startswith("torch/include/") and not name.endswith("/"):
        dest = os.path.join(out, name[len("torch/"):])
        os.makedirs(os.path.dirname(dest), exist_ok=True)
        take(torch, name, dest)
take(one("nvidia_cuda_runtime-*.whl"), "nvidia/cu13/lib/libcudart.so.13", os.path.join(out, "lib", "libcudart.so.13"))
take(one("nvidia_cuda_cupti-*.whl"), "nvidia/cu13/lib/libcupti.so.13", os.path.join(out, "lib", "libcupti.so.13"))
PY
        # Keep the cache small: the wheels are not needed once extracted.
        rm -f "$wheels"/torch-2.13.0-*.whl
        stamp_set libtorch-cpu "$key"
    fi
fi
[ -f "$libtorch/lib/libtorch_cpu.so" ] || die "libtorch at $libtorch has no lib/libtorch_cpu.so"

# 5. Tell cargo where everything is. Absolute cache paths, so clones on one
#    machine share one target dir and the 5-minute libtorch wrapper build.
mkdir -p "$repo/.cargo"
variant=$([ "$cuda" = 1 ] && echo cuda || echo cpu)
cat >"$repo/.cargo/config.toml" <<EOF
# Written by deploy/setup.sh ($variant); git-ignored. Re-run the script to change it.
[build]
# Shared by every clone on this machine (libtorch's C++ wrapper takes minutes to build).
target-dir = "$cache/target-$variant"
rustflags = ["-C", "link-arg=-Wl,-rpath,$libtorch/lib", "-C", "link-arg=-Wl,-rpath,$mujoco"]

[env]
LIBTORCH = { value = "$libtorch", force = true }
MUJOCO_DYNAMIC_LINK_DIR = { value = "$mujoco", force = true }
# Compiled into the binaries as defaults; each can still be overridden at run time.
CDP_ASSETS_DIR = { value = "$assets", force = true }
CDP_PYTHON = { value = "$venv/bin/python", force = true }
CDP_TORCH_VARIANT = { value = "$variant", force = true }
# The full PyTorch for Python (exists after --cuda or --torch-python), for the SAC benchmark.
CDP_TORCH_PYTHON = { value = "$tvenv/bin/python", force = true }
EOF
say "ready ($variant): libtorch $libtorch, MuJoCo $mujoco, assets $assets"
