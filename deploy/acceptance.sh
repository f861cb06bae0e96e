#!/usr/bin/env bash
# The learning core's acceptance experiments (oracle teacher, K = 10), then a summary table.
#
#   bash deploy/acceptance.sh SUITE [JOBS]
#
#   nav2d          cdp and edl on Nav2D, goal top right, beta 0.75, the reference
#                  schedule, seeds 0 1 2
#   exploration    cdp, smm_prior, smm exploration phases on Nav2D, seeds 0 1 2
#   half_cheetah   cdp on run_back, beta 0.5, discriminator on the velocity prior,
#                  the preferred latent f_psi, and the raw state (configs/half_cheetah.toml)
#   generalise     cdp on Nav2D beyond the shipped config: 4 goals (the reward shape
#                  alternating distance / gaussian), the true region the top 20% and
#                  the top 10% of the room (the start outside it in every case),
#                  each under both region rules: quantile over the room (beta 0.8,
#                  0.9) and the paper's eq. 6, min-max over the buffer, at the beta
#                  whose true region is the same (`cdp-learner region --beta-under`);
#                  edl beside them (no preferences: each seed is rescored against
#                  every case's region, `cdp-learner rescore`); seeds 0 1 2;
#                  50k exploration + 50k skill-learning steps
#   cheetah_tasks  cdp on HalfCheetah run and run_back with one config
#                  (configs/half_cheetah.toml), seeds 0 1 2
#   cheetah_long   cdp on run_back with each discriminator input (prior,
#                  preferred_latent, state), 200k + 200k steps, seeds 0 1 2
#   cheetah_fpsi   f_psi with the discriminator settings that serve it best in the
#                  60k + 60k screens (each member's output contributions, one
#                  shared scale, the top principal axis: docs/method.md) on
#                  run_back and run, and the velocity prior on run, 200k + 200k,
#                  seeds 0 1 2
#   beta_nav       the beta study on Nav2D: cdp at beta 0.25 0.5 0.75 0.9, the
#                  default goal and reward, 50k + 50k steps, seeds 0 1 2
#   beta_cheetah   the beta study on HalfCheetah run_back (velocity prior,
#                  configs/half_cheetah.toml): beta 0.1 0.3 0.5 0.7 0.9 under the
#                  paper's eq. 6 (min-max over the buffer) and under the
#                  quantile rule, seeds 0 1 2
#   plr_nav        Nav2D cdp with the preferred latent f_psi (eq. 13) as the
#                  discriminator's input beside the raw state, 50k + 50k, seeds 0 1 2
#   teachers       Nav2D cdp with each simulated teacher (stochastic, myopic,
#                  equal, mistake at 0.1 and 0.2; skip, and the oracle beside it,
#                  on the gaussian reward), 50k + 50k, seeds 0 1 2
#   selection      Nav2D cdp with each query selection (uniform, disagreement,
#                  entropy) at budgets 200, 500 and 1400, 50k + 50k, seeds 0 1 2
#   all            every suite above, in this order
#
# Within a suite, every case's seed 0 runs first, then seed 1, then seed 2.
# SEEDS="0" (any of 0 1 2, in the order given) runs only those seeds:
# every suite's first seed before any suite's second.
#
# CASES="NAME ..." runs only the named runs of the suite (their names as in
# docs/results/acceptance/), e.g. to rerun the cases a change of the method
# touches; a name the suite does not hold is refused.
#
# Every PROGRESS_EVERY seconds (default 600) each running run's newest
# progress line (phase, env steps, percent) goes to stderr; its whole log is
# runs/acceptance/NAME/log.txt.
#
# JOBS runs go side by side (default 2), THREADS libtorch threads each
# (default 1; e.g. JOBS=1 THREADS=2 gives one run both cores of a 2-core
# machine: it finishes sooner, two side by side finish more in all). A run
# may resume on another THREADS than it started with. Every run
# writes runs/acceptance/NAME/ (eval.json, checkpoint/); a finished run is
# skipped (so is one whose report is committed in docs/results/acceptance/,
# unless CASES names it) and an interrupted one resumes from its checkpoint,
# so the script can be stopped and started again, here or on a new machine. Each finished run's report is also copied
# to docs/results/acceptance/NAME.json (to be committed). The summary is
# `cdp-learner report`.
set -euo pipefail
repo=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$repo"
which=${1:-all}
jobs=${2:-2}
seeds=${SEEDS:-0 1 2}
progress_every=${PROGRESS_EVERY:-600}
threads=${THREADS:-1}
[[ $threads =~ ^[1-9][0-9]*$ ]] || { echo "acceptance.sh: THREADS='$threads' is not a whole number of libtorch threads above 0" >&2; exit 2; }
[[ $progress_every =~ ^[1-9][0-9]*$ ]] || { echo "acceptance.sh: PROGRESS_EVERY='$progress_every' is not a whole number of seconds above 0" >&2; exit 2; }
for s in $seeds; do
    case $s in 0|1|2) ;; *) echo "acceptance.sh: SEEDS holds '$s'; the seeds are 0, 1 and 2" >&2; exit 2 ;; esac
done
case $which in
    nav2d|exploration|half_cheetah|generalise|cheetah_tasks|cheetah_long|cheetah_fpsi|beta_nav|beta_cheetah|plr_nav|teachers|selection|all) ;;
    *) echo "acceptance.sh: no suite '$which'; the suites are listed at the top of $0" >&2; exit 2 ;;
esac
bash deploy/setup.sh
cargo build --release --workspace --bins
# A private copy of the binary, so a rebuild while the runs go on cannot
# change them; named by this script's pid, so that the copies of scripts that
# were killed (no EXIT trap runs on SIGKILL) go the next time.
tmp=${TMPDIR:-/tmp}
for old in "$tmp"/cdp-acceptance-*; do
    [ -d "$old" ] && ! kill -0 "${old##*-}" 2>/dev/null && rm -rf "$old"
done
bin="$tmp/cdp-acceptance-$$"
mkdir -p "$bin"
trap 'rm -rf "$bin"' EXIT
# A stop by signal runs the EXIT trap too (bash skips it for an untrapped signal).
trap 'exit 143' TERM
trap 'exit 130' INT
cp "$(bash deploy/bin-dir.sh)/cdp-learner" "$bin/"
out=runs/acceptance
mkdir -p "$out"

# The generalisation study's cases, one per line: NAME RULE BETA TASK-OVERRIDES.
# Each goal's region at the top 20% and 10% of the room, under the quantile
# rule and under min-max at the beta that gives the same true region.
gen_cases() {
    local goal shape top q task b
    for spec in "0.75,0.75 distance" "-0.5,0.8 gaussian" "0.0,-0.75 distance" "-0.8,-0.4 gaussian"; do
        read -r goal shape <<<"$spec"
        task="--set env.goal=[$goal] --set env.reward=$shape"
        for top in 20 10; do
            q=$(awk "BEGIN { print 1 - $top / 100 }")
            # shellcheck disable=SC2086
            b=$("$bin/cdp-learner" region --config configs/nav2d.toml $task --set preference.beta="$q" --beta-under min_max)
            echo "quantile_${shape}_g${goal/,/_}_top${top} quantile $q $task"
            echo "min_max_${shape}_g${goal/,/_}_top${top} min_max $b $task"
        done
    done
}

# Every case's rescored edl report of the generalisation study, from each
# finished gen_edl_sN (the same skills, scored against the case's region).
rescore_edl() {
    local seed case rule beta task
    for seed in $seeds; do
        local edl="docs/results/acceptance/gen_edl_s$seed.json"
        [ -f "$edl" ] || continue
        gen_cases | while read -r case rule beta task; do
            # shellcheck disable=SC2086
            "$bin/cdp-learner" rescore "$edl" $task --set preference.region="$rule" --set preference.beta="$beta" \
                --out "docs/results/acceptance/gen_edl_${case}_s$seed.json" >/dev/null
        done
        echo "[acceptance] gen_edl_s$seed: rescored against every case's region (docs/results/acceptance/gen_edl_*_s$seed.json)" >&2
    done
}

# One line per run: NAME CONFIG [--set KEY=VALUE ...]
list() {
    local c=configs/nav2d.toml h=configs/half_cheetah.toml
    local every="--set schedule.checkpoint_every=10000 --set threads=$threads"
    if [ "$which" = nav2d ] || [ "$which" = all ]; then
        for seed in $seeds; do
            for m in cdp edl; do
                echo "nav2d_${m}_s$seed $c $every --set method=$m --set seed=$seed"
            done
        done
    fi
    if [ "$which" = exploration ] || [ "$which" = all ]; then
        for seed in $seeds; do
            for m in cdp smm_prior smm; do
                echo "explore_${m}_s$seed $c $every --set method=$m --set seed=$seed --set schedule.skill_steps=0"
            done
        done
    fi
    if [ "$which" = half_cheetah ] || [ "$which" = all ]; then
        for input in prior preferred_latent state; do
            echo "cheetah_$input $h $every --set discovery.input=$input"
        done
    fi
    if [ "$which" = generalise ] || [ "$which" = all ]; then
        for seed in $seeds; do
            echo "gen_edl_s$seed $c $every --set seed=$seed --set schedule.skill_steps=50000 --set method=edl"
            gen_cases | while read -r case rule beta task; do
                echo "gen_${case}_s$seed $c $every --set seed=$seed --set schedule.skill_steps=50000 $task --set preference.region=$rule --set preference.beta=$beta$([ "$rule" = min_max ] && echo " --set preference.reference=buffer")"
            done
        done
    fi
    if [ "$which" = cheetah_tasks ] || [ "$which" = all ]; then
        for seed in $seeds; do
            for task in run run_back; do
                echo "cheetah_${task}_s$seed $h $every --set seed=$seed --set env.task=$task"
            done
        done
    fi
    # The Nav2D cases of the paper's further studies: the default goal and reward, 50k + 50k.
    local nav="$c $every --set schedule.skill_steps=50000"
    if [ "$which" = cheetah_long ] || [ "$which" = all ]; then
        for seed in $seeds; do
            for input in prior preferred_latent state; do
                echo "cheetah_long_${input}_s$seed $h $every --set seed=$seed --set env.task=run_back --set discovery.input=$input --set schedule.explore_steps=200000 --set schedule.skill_steps=200000"
            done
        done
    fi
    if [ "$which" = cheetah_fpsi ] || [ "$which" = all ]; then
        local long="$h $every --set schedule.explore_steps=200000 --set schedule.skill_steps=200000"
        local fpsi="--set discovery.input=preferred_latent --set discovery.latent=contributions --set discriminator.scale=shared --set discriminator.project=1"
        for seed in $seeds; do
            for task in run_back run; do
                echo "cheetah_fpsi_${task}_s$seed $long --set seed=$seed --set env.task=$task $fpsi"
            done
            echo "cheetah_prior_run_s$seed $long --set seed=$seed --set env.task=run --set discovery.input=prior"
        done
    fi
    if [ "$which" = beta_nav ] || [ "$which" = all ]; then
        for seed in $seeds; do
            for beta in 0.25 0.5 0.75 0.9; do
                echo "beta_nav_b${beta}_s$seed $nav --set seed=$seed --set preference.beta=$beta"
            done
        done
    fi
    if [ "$which" = beta_cheetah ] || [ "$which" = all ]; then
        for seed in $seeds; do
            for rule in min_max quantile; do
                for beta in 0.1 0.3 0.5 0.7 0.9; do
                    echo "beta_cheetah_${rule}_b${beta}_s$seed $h $every --set seed=$seed --set env.task=run_back --set preference.region=$rule --set preference.beta=$beta"
                done
            done
        done
    fi
    if [ "$which" = plr_nav ] || [ "$which" = all ]; then
        for seed in $seeds; do
            for input in preferred_latent state; do
                echo "plr_nav_${input}_s$seed $nav --set seed=$seed --set discovery.input=$input"
            done
        done
    fi
    if [ "$which" = teachers ] || [ "$which" = all ]; then
        for seed in $seeds; do
            for kind in stochastic myopic equal; do
                echo "teacher_${kind}_s$seed $nav --set seed=$seed --set teacher.seed=$seed --set teacher.kind=$kind"
            done
            # skip answers only when a segment earns a share of the typical
            # return, so it needs non-negative rewards: the gaussian reward,
            # beside the oracle on the same reward.
            for kind in skip oracle; do
                echo "teacher_${kind}_gaussian_s$seed $nav --set seed=$seed --set teacher.seed=$seed --set teacher.kind=$kind --set env.reward=gaussian"
            done
            for p in 0.1 0.2; do
                echo "teacher_mistake${p}_s$seed $nav --set seed=$seed --set teacher.seed=$seed --set teacher.kind=mistake --set teacher.mistake_prob=$p"
            done
        done
    fi
    if [ "$which" = selection ] || [ "$which" = all ]; then
        for seed in $seeds; do
            for sel in uniform disagreement entropy; do
                for budget in 200 500 1400; do
                    echo "select_${sel}_n${budget}_s$seed $nav --set seed=$seed --set preference.selection=$sel --set preference.budget=$budget"
                done
            done
        done
    fi
}

run_one() {
    local name=$1; shift
    local config=$1; shift
    local dir="$out/$name"
    if [ -f "$dir/eval.json" ]; then
        echo "[acceptance] $name: done already" >&2
        return 0
    fi
    # Finished on an earlier machine: its committed report stands, unless
    # CASES names the run (to run it again after a change of the method).
    if [ -f "docs/results/acceptance/$name.json" ] && ! grep -qw -- "$name" <<<"${CASES:-}"; then
        echo "[acceptance] $name: done already (docs/results/acceptance/$name.json; name it in CASES to run it again)" >&2
        return 0
    fi
    local resume=()
    [ -d "$dir/checkpoint" ] && resume=(--resume "$dir/checkpoint")
    echo "[acceptance] $name: starting${resume:+ ${resume[*]}} (log: $dir/log.txt)" >&2
    mkdir -p "$dir"
    # A resumed run's log goes on after the earlier legs'.
    echo "[acceptance] $(date -u +%FT%TZ) starting${resume:+ ${resume[*]}}" >>"$dir/log.txt"
    # The newest progress line now and then (when it is new), until the run
    # ends or this shell dies ($$: a Ctrl-C, which a background job ignores).
    (
        trap 'kill $nap 2>/dev/null; exit 0' TERM
        last=
        while kill -0 $$ 2>/dev/null; do
            sleep "$progress_every" & nap=$!
            wait $nap
            line=$(grep -o '[A-Za-z]*: env steps [0-9]*/[0-9]* ([0-9]*%)' "$dir/log.txt" | tail -n 1) || true
            [ -n "$line" ] && [ "$line" != "$last" ] && echo "[acceptance] $name: $line" >&2
            last=$line
        done
    ) &
    reporter=$!
    trap 'kill $reporter 2>/dev/null' RETURN
    if "$bin/cdp-learner" train --config "$config" "$@" --out "$dir" "${resume[@]}" --progress-every 60 >"$dir/table.txt" 2>>"$dir/log.txt"; then
        mkdir -p docs/results/acceptance
        cp "$dir/eval.json" "docs/results/acceptance/$name.json"
        echo "[acceptance] $name: finished (docs/results/acceptance/$name.json)" >&2
    else
        echo "[acceptance] $name: FAILED (see $dir/log.txt)" >&2
        return 1
    fi
}
export -f run_one
export out bin progress_every

# The runs CASES names, or every run of the suite.
chosen() {
    local all
    all=$(list)
    if [ -z "${CASES:-}" ]; then
        printf '%s\n' "$all"
        return
    fi
    local name
    for name in $CASES; do
        grep -q "^$name " <<<"$all" || { echo "acceptance.sh: suite '$which' has no run '$name' (CASES); its runs: $(cut -d' ' -f1 <<<"$all" | tr '\n' ' ')" >&2; return 2; }
    done
    grep -E "^($(tr ' ' '|' <<<"$CASES" | sed 's/|*$//')) " <<<"$all"
}
runs=$(chosen)
status=0
xargs -P "$jobs" -L 1 bash -c 'run_one "$@"' _ <<<"$runs" || status=$?
if [ "$which" = generalise ] || [ "$which" = all ]; then
    rescore_edl
fi
# The summary: each chosen run's report, from this machine or committed.
reports=()
while read -r name _; do
    if [ -f "$out/$name/eval.json" ]; then
        reports+=("$out/$name/eval.json")
    elif [ -f "docs/results/acceptance/$name.json" ]; then
        reports+=("docs/results/acceptance/$name.json")
    fi
done <<<"$runs"
if [ ${#reports[@]} -gt 0 ]; then
    "$bin/cdp-learner" report "${reports[@]}"
fi
exit $status
