#!/usr/bin/env bash
# Plain SAC, ours against Stable-Baselines3, on HalfCheetah-v5's own reward:
# same networks (2 x 300), batch 256, one update per env step, the same torch
# threads, the same float32 matmul precision, the same number of env steps;
# then both learning curves and speeds.
#
#   bash deploy/compare/sac_vs_sb3.sh [STEPS [SEED [THREADS [MATMUL]]]]   (default 100000 0 2 auto)
#
# MATMUL: fp32, bf16 (matmul inputs in bfloat16 on both sides; needs a CPU with
# AMX-BF16 or AVX512-BF16) or auto (bf16 where the CPU has it, as our `matmul = "auto"`).
#
# Ours: `cdp-learner train --config configs/half_cheetah_sac.toml` (one
# process: env, learner, evaluation). Theirs: deploy/compare/sb3_sac.py.
# Output in runs/sac_vs_sb3/: ours/eval.json, sb3.json, and a summary on stdout.
# Needs `deploy/setup.sh --sb3` (run here if missing; idempotent).
set -euo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)
cd "$repo"
steps=${1:-100000}
seed=${2:-0}
threads=${3:-2}
matmul=${4:-auto}
if [ "$matmul" = auto ]; then
    if grep -qwE 'amx_bf16|avx512_bf16' /proc/cpuinfo; then matmul=bf16; else matmul=fp32; fi
fi
out=runs/sac_vs_sb3
bash deploy/setup.sh --sb3
cargo build --release -p cdp-learner --bins
bin="$(bash deploy/bin-dir.sh)"
python="${CDP_CACHE:-$HOME/.cache/cdp}/venv-torch-cuda/bin/python"
mkdir -p "$out"
echo "[compare] ours: $steps env steps of SAC, seed $seed, $threads threads, $matmul matmuls" >&2
"$bin/cdp-learner" train --config configs/half_cheetah_sac.toml --out "$out/ours" \
    --set schedule.skill_steps="$steps" --set seed="$seed" --set threads="$threads" --set matmul="\"$matmul\"" >"$out/ours.txt"
echo "[compare] Stable-Baselines3: the same" >&2
"$python" deploy/compare/sb3_sac.py --steps "$steps" --seed "$seed" --threads "$threads" --matmul "$matmul" >"$out/sb3.json"
"$python" - "$out/ours/eval.json" "$out/sb3.json" <<'PY'
import json, sys
ours, sb3 = json.load(open(sys.argv[1])), json.load(open(sys.argv[2]))
def last(curve, n=10):
    r = [x[1] for x in curve[-n:]]
    return sum(r) / len(r)
o_steps = ours["eval"]["skill_steps"]
o_rate = o_steps / ours["wall_seconds"]
print(f"ours: {o_rate:.1f} env steps/s ({ours['wall_seconds']:.0f} s for {o_steps} steps, with start-up and evaluation); "
      f"mean return of the last 10 training episodes {last(ours['returns']['skill_learning']):.1f}; evaluation return {ours['eval']['eval_return']:.1f}")
print(f"sb3:  {sb3['env_steps_per_second']:.1f} env steps/s ({sb3['seconds']:.0f} s of learn()); "
      f"mean return of the last 10 training episodes {last(sb3['returns']):.1f}; evaluation return {sb3['eval_return']:.1f}")
print(f"speed ratio ours / sb3: {o_rate / sb3['env_steps_per_second']:.2f}x (goal >= 3x)")
for name, curve in (("ours", ours["returns"]["skill_learning"]), ("sb3", sb3["returns"])):
    marks = [c for c in curve if c[0] % 10000 == 0 or c is curve[-1]]
    print(f"{name} curve (env step: episode return): " + ", ".join(f"{s}: {r:.0f}" for s, r in marks))
PY
