#!/usr/bin/env bash
# VSOP where every return is negative, with its remedy (configs/mujoco/vsop_negative_returns.toml), beside
# VSOP at its defaults, VSOP with the remedy's lambda alone (benchmark/configs/vsop_gae_lambda_095.toml) and
# PPO, through benchmark/run.py, seeds 1-3 by default:
#   Pusher-v5 and Reacher-v4 at 1M steps, and PointMass-v0 (benchmark/point_mass.py) at 100k: 3 x 4 x 3 runs;
#   Hopper-v4, whose returns are positive, at 1M steps, seeds 1 and 2: VSOP with and without the remedy.
# The grids go seed by seed and env by env, the methods alternating, so that a grid stopped early has
# every method on the same tasks and seeds.
#
# Usage (from anywhere; runs land in grids/negative_returns/runs of the repository root unless --cwd says
# otherwise):
#   uv run bash benchmark/negative_returns.sh --workers 2
#   uv run bash benchmark/negative_returns.sh --dry-run    # look first
# then export the finished runs (small CSVs, to keep) and report them:
#   uv run python benchmark/export.py grids/negative_returns/runs --out benchmark/results/negative_returns/runs
#   uv run python benchmark/report.py benchmark/results/negative_returns/runs --out benchmark/results/negative_returns \
#       --exp-names vsop_continuous vsop_negative_returns vsop_gae_lambda_095 ppo_continuous --rank-scores --overwrite
#
# Stopped, the runs save a checkpoint; the same command started again continues them and skips the
# finished ones and those already exported to benchmark/results/negative_returns/runs.
# Arguments before `--` go to run.py, those after it to every training run (after the grid's own).
# PYTHON picks the interpreter (default: python, e.g. under `uv run`).
# shellcheck disable=SC2086  # SEEDS is a word list on purpose
set -euo pipefail

cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python}
SEEDS=${SEEDS:-"1 2 3"}
HOPPER_SEEDS=${HOPPER_SEEDS:-"1 2"}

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

REMEDY=configs/mujoco/vsop_negative_returns.toml
LAMBDA=benchmark/configs/vsop_gae_lambda_095.toml
ARMS=("vsop_continuous.py vsop_continuous.py vsop_continuous.py ppo_continuous.py" "none $REMEDY $LAMBDA none")
worst=0
grid() {  # grid ENV_IDS SEEDS STEPS SCRIPTS CONFIGS
    local status=0
    $PYTHON benchmark/run.py \
        --cwd grids/negative_returns \
        --skip-exported benchmark/results/negative_returns/runs \
        --env-ids $1 --seeds $2 --scripts $4 --configs $5 --pair \
        ${tool_args[@]+"${tool_args[@]}"} \
        -- --total-timesteps "$3" --no-cuda ${run_args[@]+"${run_args[@]}"} || status=$?
    if [[ $status == 130 || $status == 2 ]]; then
        exit "$status"
    fi
    worst=$(( status > worst ? status : worst ))
}
grid "Pusher-v5 Reacher-v4" "$SEEDS" 1000000 "${ARMS[@]}"
grid "benchmark.point_mass:PointMass-v0" "$SEEDS" 100000 "${ARMS[@]}"
grid "Hopper-v4" "$HOPPER_SEEDS" 1000000 "vsop_continuous.py vsop_continuous.py" "none $REMEDY"
exit "$worst"
