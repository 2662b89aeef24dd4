#!/usr/bin/env bash
# The paper's MuJoCo comparison (Figure 9, and the abstract's aggregate claim) at its own budget: VSOP
# against PPO on Gymnasium MuJoCo, 3M steps, through benchmark/run.py: 2 scripts x 6 envs x 5 seeds = 60
# runs by default. Pusher is Pusher-v5: Gymnasium's Pusher-v4 runs only under mujoco < 3.
# Each script's defaults are its Table 3 column (configs/mujoco/*.toml hold the same values, and
# the tests keep the two equal), so the runs take no config and their exp names are the scripts'
# stems: vsop_continuous, ppo_continuous. The runs go seed by seed and env by env, alternating the
# scripts, so that a grid stopped early has both algorithms on the same tasks and seeds.
#
# Usage (from anywhere; runs land in grids/mujoco_3m/runs of the repository root unless --cwd says
# otherwise; relative paths among the arguments are taken from the repository root):
#   uv run bash benchmark/mujoco_3m.sh --workers 1       # one run at a time
#   uv run bash benchmark/mujoco_3m.sh --dry-run         # look first
#   SCRIPTS="a3c_continuous.py vsppo_continuous.py" uv run bash benchmark/mujoco_3m.sh   # the other baselines
#   ENV_IDS="Hopper-v4 Walker2d-v4 HalfCheetah-v4" uv run bash benchmark/mujoco_3m.sh   # the first three tasks
# then export the finished runs (small CSVs, to keep) and report them:
#   uv run python benchmark/export.py grids/mujoco_3m/runs --out benchmark/results/mujoco_3m/runs
#   uv run python benchmark/report.py benchmark/results/mujoco_3m/runs --out benchmark/results/mujoco_3m \
#       --exp-names vsop_continuous ppo_continuous --compare vsop_continuous ppo_continuous --rank-scores --overwrite
#
# Stopped (Ctrl-C, or SIGTERM from a scheduler), the runs save a checkpoint; the same command
# started again continues them and skips the finished ones, and on any machine it skips the runs
# already exported to benchmark/results/mujoco_3m/runs (the committed results).
#
# Arguments before `--` go to run.py, those after it to every training run
# (after this preset's --total-timesteps and --no-cuda, so they can override them).
# PYTHON picks the interpreter (default: python, e.g. under `uv run`).
set -euo pipefail

cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python}
SCRIPTS=${SCRIPTS:-"vsop_continuous.py ppo_continuous.py"}
ENV_IDS=${ENV_IDS:-"Hopper-v4 Walker2d-v4 HalfCheetah-v4 Ant-v4 Humanoid-v4 Pusher-v5"}
SEEDS=${SEEDS:-"1 2 3 4 5"}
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

# shellcheck disable=SC2086  # SCRIPTS, ENV_IDS and SEEDS are word lists on purpose
exec $PYTHON benchmark/run.py \
    --cwd grids/mujoco_3m \
    --skip-exported benchmark/results/mujoco_3m/runs \
    --scripts $SCRIPTS \
    --env-ids $ENV_IDS \
    --seeds $SEEDS \
    ${tool_args[@]+"${tool_args[@]}"} \
    -- --total-timesteps "$TOTAL_TIMESTEPS" --no-cuda ${run_args[@]+"${run_args[@]}"}
