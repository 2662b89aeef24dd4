#!/usr/bin/env bash
# The paper's Classic Control comparison (Table 9's rank scores, Figure 11): VSOP, PPO, A3C and DPO on
# CartPole-v1 and Acrobot-v1 (the *_discrete.py scripts) and Pendulum-v1 and MountainCarContinuous-v0
# (the *_continuous.py scripts), each method with its configs/classic/{method}.toml (the paper's Table 7
# and the authors' gymnax code, 5e5 steps), through benchmark/run.py: 4 x 4 x 10 = 160 runs by default.
# The exp names are the configs' stems (vsop, ppo, a3c, dpo), the same in both families. run.py crosses
# scripts x configs x env ids, so each seed, method and family is a grid call of its own, all in one
# folder: seed after seed, and within a seed the discrete envs first, then the continuous ones, method
# after method, so that a grid stopped early has every method on every env for the seeds it reached
# (Table 9's paired t-tests pair the seeds).
#
# Usage (from anywhere; runs land in grids/classic/runs of the repository root unless --cwd says
# otherwise; relative paths among the arguments are taken from the repository root):
#   uv run bash benchmark/classic.sh --workers 2
#   uv run bash benchmark/classic.sh --dry-run         # look first
#   METHODS="vsop ppo" SEEDS="1 2 3" uv run bash benchmark/classic.sh
# then export the finished runs (small CSVs, to keep) and report them:
#   uv run python benchmark/export.py grids/classic/runs --out benchmark/results/classic/runs
#   uv run python benchmark/report.py benchmark/results/classic/runs --out benchmark/results/classic \
#       --exp-names vsop dpo ppo a3c --rank-scores --curve-ci 0.68 --overwrite
#
# Stopped (Ctrl-C, or SIGTERM from a scheduler), the runs save a checkpoint; the same command started
# again continues them and skips the finished ones, and on any machine it skips the runs already
# exported to benchmark/results/classic/runs (the committed results). A grid call that was stopped
# (run.py's 130) or got bad input (2) ends the preset; the exit code is the worst of the calls
# (130, then 2, then 1 some runs failed, then 75 some were stopped from outside, then 0).
#
# Arguments before `--` go to run.py, those after it to every training run (after this preset's
# --no-cuda, and for the continuous scripts --no-clip-action; the budget is the configs' total_timesteps, e.g.
# `-- --total-timesteps 100000` overrides it). An empty DISCRETE_ENV_IDS or CONTINUOUS_ENV_IDS leaves that family out.
# PYTHON picks the interpreter (default: python, e.g. under `uv run`).
set -euo pipefail

cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python}
METHODS=${METHODS:-"vsop ppo a3c dpo"}
DISCRETE_ENV_IDS=${DISCRETE_ENV_IDS-"CartPole-v1 Acrobot-v1"}
CONTINUOUS_ENV_IDS=${CONTINUOUS_ENV_IDS-"Pendulum-v1 MountainCarContinuous-v0"}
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
    for family in discrete continuous; do
        if [[ $family == discrete ]]; then
            env_ids=$DISCRETE_ENV_IDS
            family_args=()
        else
            env_ids=$CONTINUOUS_ENV_IDS
            # the authors' gymnax envs get the raw Gaussian sample: MountainCarContinuous charges its action
            # cost on it, and both envs clip the force or torque they apply themselves
            family_args=(--no-clip-action)
        fi
        if [[ -z ${env_ids// /} ]]; then
            continue
        fi
        for method in $METHODS; do
            status=0
            # shellcheck disable=SC2086  # env_ids is a word list on purpose
            $PYTHON benchmark/run.py \
                --cwd grids/classic \
                --skip-exported benchmark/results/classic/runs \
                --scripts "${method}_${family}.py" \
                --configs "configs/classic/${method}.toml" \
                --env-ids $env_ids \
                --seeds "$seed" \
                ${tool_args[@]+"${tool_args[@]}"} \
                -- --no-cuda ${family_args[@]+"${family_args[@]}"} ${run_args[@]+"${run_args[@]}"} || status=$?
            statuses+=("$status")
            if [[ $status == 130 || $status == 2 ]]; then
                exit "$status"
            fi
        done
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
