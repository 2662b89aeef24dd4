#!/usr/bin/env bash
# The paper's ProcGen comparison (Appendix E.3, Table 8): VSOP and PPO on the 16 games of ProcGen's
# easy generalisation protocol (train on 200 levels, test on the full distribution), 25M steps each,
# 3 seeds by default, through benchmark/run.py (2 x 16 x 3 = 96 runs). Each script's defaults are
# its Table 8 column (configs/procgen/*.toml hold the same values), so the runs take no config.
#
# Usage (from anywhere; runs land in grids/procgen/runs of the repository root unless --cwd says
# otherwise; relative paths among the arguments are taken from the repository root):
#   uv run bash benchmark/procgen.sh --workers 1          # one run at a time (one GPU)
#   uv run bash benchmark/procgen.sh --dry-run            # look first
#   uv run bash benchmark/procgen.sh --ray-address auto   # on a Ray cluster
#   ENV_IDS="coinrun starpilot" SEEDS="1 2" uv run bash benchmark/procgen.sh -- --no-compile
# then the training and the test levels as two reports:
#   uv run python benchmark/report.py grids/procgen/runs --out grids/procgen/report/train --compare vsop_procgen ppo_procgen
#   uv run python benchmark/report.py grids/procgen/runs --out grids/procgen/report/test --compare vsop_procgen ppo_procgen \
#       --return-tag test/episodic_return
# (normalised with the easy-mode R_min and R_max of Cobbe et al. 2020 in benchmark/reference_scores.csv).
#
# Stopped (Ctrl-C, or SIGTERM from a scheduler), the runs save a checkpoint; the same command
# started again continues them and skips the finished ones.
#
# Arguments before `--` go to run.py, those after it to every training run
# (after this preset's --total-timesteps, so they can override it).
# PYTHON picks the interpreter (default: python, e.g. under `uv run`). EnvPool's ProcGen needs the
# procgen extra (uv: part of the default environment) and the Qt 5 runtime (Debian: libqt5gui5).
set -euo pipefail

cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python}
ENV_IDS=${ENV_IDS:-"bigfish bossfight caveflyer chaser climber coinrun dodgeball fruitbot heist jumper leaper maze miner ninja plunder starpilot"}
SEEDS=${SEEDS:-"1 2 3"}
TOTAL_TIMESTEPS=${TOTAL_TIMESTEPS:-25000000}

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

# shellcheck disable=SC2086  # ENV_IDS and SEEDS are word lists on purpose
exec $PYTHON benchmark/run.py \
    --cwd grids/procgen \
    --scripts vsop_procgen.py ppo_procgen.py \
    --env-ids $ENV_IDS \
    --seeds $SEEDS \
    ${tool_args[@]+"${tool_args[@]}"} \
    -- --total-timesteps "$TOTAL_TIMESTEPS" ${run_args[@]+"${run_args[@]}"}
