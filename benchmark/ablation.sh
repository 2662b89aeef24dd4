#!/usr/bin/env bash
# The paper's Table 2 ablation: VSOP and its three ablations (no spectral norm,
# no Thompson sampling, no ReLU on the advantages), and the all-actions column
# (rmpg_continuous.py with configs/mujoco/rmpg.toml), on the Gymnasium MuJoCo suite,
# 10 seeds, 3M steps each, through benchmark/run.py: two grids in one folder,
# 4 x 11 x 10 = 440 VSOP runs, then 11 x 10 = 110 RMPG runs.
#
# Usage (from anywhere; runs land in grids/ablation/runs of the repository root unless --cwd says
# otherwise; relative paths among the arguments are taken from the repository root):
#   uv run bash benchmark/ablation.sh                          # local pool, one run per core
#   uv run bash benchmark/ablation.sh --workers 8 --dry-run    # look first
#   uv run bash benchmark/ablation.sh --ray-address auto       # on a Ray cluster
#   uv run bash benchmark/ablation.sh --workers 4 -- --cuda    # after `--`: flags for every run
#   ENV_IDS="Hopper-v4 Walker2d-v4" SEEDS="1 2 3" uv run bash benchmark/ablation.sh
# then:
#   uv run python benchmark/report.py grids/ablation/runs --out grids/ablation/report --compare vsop vsop_no_relu
#
# Stopped (Ctrl-C, or SIGTERM from a scheduler), the runs save a checkpoint; the same command
# started again continues them and skips the finished ones. The RMPG grid starts after the VSOP
# grid unless that one was stopped (run.py's 130) or got bad input (2); the exit code is the
# worse of the two (1 some runs failed, then 75 some were stopped from outside, then 0).
#
# Arguments before `--` go to run.py, those after it to every training run
# (after this preset's --total-timesteps and --no-cuda, so they can override them).
# PYTHON picks the interpreter (default: python, e.g. under `uv run`).
#
# Pusher: Gymnasium's Pusher-v4 only runs with mujoco<3, so the suite uses
# Pusher-v5: the same task and reward weights, with the object's density fixed
# (what breaks v4 under mujoco 3) and the distance rewards taken after the physics step.
set -euo pipefail

cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python}
ENV_IDS=${ENV_IDS:-"Ant-v4 HalfCheetah-v4 Hopper-v4 Humanoid-v4 HumanoidStandup-v4 InvertedDoublePendulum-v4 InvertedPendulum-v4 Pusher-v5 Reacher-v4 Swimmer-v4 Walker2d-v4"}
SEEDS=${SEEDS:-"1 2 3 4 5 6 7 8 9 10"}
TOTAL_TIMESTEPS=${TOTAL_TIMESTEPS:-3000000}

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

grid() {
    # shellcheck disable=SC2086  # ENV_IDS and SEEDS are word lists on purpose
    $PYTHON benchmark/run.py \
        --cwd grids/ablation \
        "$@" \
        --env-ids $ENV_IDS \
        --seeds $SEEDS \
        ${tool_args[@]+"${tool_args[@]}"} \
        -- --total-timesteps "$TOTAL_TIMESTEPS" --no-cuda ${run_args[@]+"${run_args[@]}"}
}

status=0
grid --scripts vsop_continuous.py \
    --configs configs/mujoco/vsop.toml configs/mujoco/vsop_no_spectral.toml \
              configs/mujoco/vsop_no_thompson.toml configs/mujoco/vsop_no_relu.toml || status=$?
if [[ $status == 130 || $status == 2 ]]; then
    exit "$status"
fi
rmpg_status=0
grid --scripts rmpg_continuous.py --configs configs/mujoco/rmpg.toml || rmpg_status=$?
for code in 130 2 1 75; do
    if [[ $status == "$code" || $rmpg_status == "$code" ]]; then
        exit "$code"
    fi
done
exit $(( status > rmpg_status ? status : rmpg_status ))
