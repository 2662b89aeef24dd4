#!/usr/bin/env bash
# The paper's MinAtar comparison (Table 9's rank scores, Figure 12): VSOP, PPO, A3C and DPO on Asterix,
# Breakout, Freeway and SpaceInvaders (the minatar package's MinAtar/{game}-v1 ids, made as gymnax's: see the
# README) with the *_discrete.py scripts, each method with its configs/minatar/{method}.toml (the paper's
# Table 5 and the authors' gymnax code, 1e7 steps), through benchmark/run.py: 4 x 4 x 10 = 160 runs by
# default. The exp names are the configs' stems (vsop, ppo, a3c, dpo). run.py crosses scripts x configs x
# env ids, so each seed and method is a grid call of its own, all in one folder: seed after seed, method
# after method, so that a grid stopped early has every method on every game for the seeds it reached
# (Table 9's paired t-tests pair the seeds). At 1e7 steps a run is long on a CPU: see the README's timing.
#
# Usage (from anywhere; runs land in grids/minatar/runs of the repository root unless --cwd says
# otherwise; relative paths among the arguments are taken from the repository root):
#   uv run --extra minatar bash benchmark/minatar.sh --workers 2
#   uv run --extra minatar bash benchmark/minatar.sh --dry-run         # look first
#   METHODS="vsop ppo" ENV_IDS=MinAtar/Breakout-v1 SEEDS="1 2" uv run --extra minatar bash benchmark/minatar.sh \
#       --cwd grids/minatar_1m -- --total-timesteps 1000000            # the presets' check: Breakout at 1M
# (one run per grid call there, so one at a time: the README's run.py commands run the two seeds together)
# then export the finished runs (small CSVs, to keep) and report them:
#   uv run python benchmark/export.py grids/minatar/runs --out benchmark/results/minatar/runs
#   uv run python benchmark/report.py benchmark/results/minatar/runs --out benchmark/results/minatar \
#       --exp-names vsop dpo ppo a3c --rank-scores --overwrite
#
# Stopped (Ctrl-C, or SIGTERM from a scheduler), the runs save a checkpoint; the same command started
# again continues them and skips the finished ones, and on any machine it skips the runs already
# exported to benchmark/results/minatar/runs (the committed results). A grid call that was stopped
# (run.py's 130) or got bad input (2) ends the preset; the exit code is the worst of the calls
# (130, then 2, then 1 some runs failed, then 75 some were stopped from outside, then 0).
#
# Arguments before `--` go to run.py, those after it to every training run (after this preset's
# --no-cuda; the budget is the configs' total_timesteps, e.g. `-- --total-timesteps 1000000` overrides it).
# PYTHON picks the interpreter (default: python, e.g. under `uv run`).
set -euo pipefail

cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python}
METHODS=${METHODS:-"vsop ppo a3c dpo"}
ENV_IDS=${ENV_IDS:-"MinAtar/Asterix-v1 MinAtar/Breakout-v1 MinAtar/Freeway-v1 MinAtar/SpaceInvaders-v1"}
SEEDS=${SEEDS:-"1 2 3 4 5 6 7 8 9 10"}

tool_args=()
run_args=()
seen_sep=0
for arg in "$@"; do
    if [[ $seen_sep == 0 && $arg == "--" ]]; then
        seen_sep=1
    elif [[ $seen_sep == 0 ]]; then
        tool_args+=("$arg")
    else
        run_args+=("$arg")
    fi
done

statuses=()
for seed in $SEEDS; do
    for method in $METHODS; do
        status=0
        # shellcheck disable=SC2086  # ENV_IDS is a word list on purpose
        $PYTHON benchmark/run.py \
            --cwd grids/minatar \
            --skip-exported benchmark/results/minatar/runs \
            --scripts "${method}_discrete.py" \
            --configs "configs/minatar/${method}.toml" \
            --env-ids $ENV_IDS \
            --seeds "$seed" \
            ${tool_args[@]+"${tool_args[@]}"} \
            -- --no-cuda ${run_args[@]+"${run_args[@]}"} || status=$?
        statuses+=("$status")
        if [[ $status == 130 || $status == 2 ]]; then
            exit "$status"
        fi
    done
done
for code in 1 75; do
    for status in "${statuses[@]}"; do
        if [[ $status == "$code" ]]; then
            exit "$code"
        fi
    done
done
worst=0
for status in "${statuses[@]}"; do
    worst=$(( status > worst ? status : worst ))
done
exit "$worst"
