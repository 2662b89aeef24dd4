"""Steps per second of vsop_continuous.py against Stable-Baselines3 PPO set up like CleanRL's PPO.

Usage (the SB3 side needs the `sb3` extra):
    uv run --extra sb3 python benchmark/sps_vs_sb3.py
    uv run --extra sb3 python benchmark/sps_vs_sb3.py --repeats 5 --total-timesteps 40960
    # vsop with 8 async envs against 1 env; 8 envs take 8x the steps per iteration,
    # so that variant gets its own budget of as many iterations:
    python benchmark/sps_vs_sb3.py --no-sb3 \\
        --vsop-variants "--num-envs 8 --async-envs --total-timesteps 163840"

Compared, interleaved as in sps.py (same measurement: env steps per second
from the end of the first iteration to the end of the last, read from the
wall times of the `charts/SPS` points each child wrote, so start-up and the
first iteration are left out for both):
  vsop      vsop_continuous.py with its default hyperparameters, 1 env, `--no-cuda`;
  sb3_ppo   benchmark/sb3_ppo.py: SB3 PPO with CleanRL's PPO settings (1 env,
            2048 steps per rollout, minibatches of 64, 10 epochs, 64x64 tanh
            nets, orthogonal init, VecNormalize, lr 3e-4, GAE lambda 0.95) on
            the CPU, in its own subprocess;
  vsop ...  one more vsop_continuous.py command per `--vsop-variants` entry
            (its flags added to vsop's).
Each child runs the same env for the same `--total-timesteps` (default 10
iterations of 2048 steps) with `--threads` torch/BLAS threads (default 1;
passed as OMP_NUM_THREADS/MKL_NUM_THREADS and as both scripts' `--torch-threads`).
Prints a markdown table of the median SPS over `--repeats` and the ratio to vsop.
"""

from __future__ import annotations

import importlib.util
import shlex
import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a file: make the `benchmark` package importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmark.common import ArgumentParser, UsageError, exit_on_usage_error, require_file
from benchmark.sps import Variant, add_common_args, check_common_args, run_and_print

ROOT = Path(__file__).resolve().parent.parent
VSOP = ROOT / "vsop_continuous.py"
SB3_PPO = Path(__file__).resolve().parent / "sb3_ppo.py"


def build_variants(vsop_variants: list[str], with_sb3: bool, threads: int = 1) -> list[Variant]:
    require_file(VSOP, "script")
    # Both scripts set torch's thread count themselves (vsop defaults to 1), so the cap is passed as a flag too.
    common = ("--no-cuda",) + (("--torch-threads", str(threads)) if threads > 0 else ())
    variants = [Variant("vsop", VSOP, common)]
    if with_sb3:
        variants.append(Variant("sb3_ppo", SB3_PPO, common))
    for flags in vsop_variants:
        if not flags.strip():
            raise UsageError("empty --vsop-variants entry")
        # Variant.parse checks the flags and makes file arguments absolute.
        variants.append(Variant.parse(f"{shlex.quote(str(VSOP))} {shlex.join(common)} {flags}", label=f"vsop {flags}"))
    if len({v.label for v in variants}) != len(variants):
        raise UsageError("two --vsop-variants entries are the same")
    return variants


@exit_on_usage_error
def main(argv: list[str] | None = None) -> int:
    p = ArgumentParser(prog="sps_vs_sb3.py", description=__doc__)
    p.add_argument("--env-id", default="Hopper-v4")
    p.add_argument(
        "--vsop-variants",
        nargs="+",
        default=[],
        metavar="FLAGS",
        help="more vsop commands to time, each a quoted string of flags, e.g. '--num-envs 8 --async-envs'",
    )
    p.add_argument("--no-sb3", action="store_true", help="time only vsop and its variants")
    add_common_args(p, total_default=10 * 2048)
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    check_common_args(args)
    with_sb3 = not args.no_sb3
    if with_sb3 and importlib.util.find_spec("stable_baselines3") is None:
        raise UsageError(
            "stable-baselines3 is not installed: run with `uv run --extra sb3 python benchmark/sps_vs_sb3.py`,"
            " or pass --no-sb3"
        )
    variants = build_variants(args.vsop_variants, with_sb3, args.threads)
    return run_and_print(variants, args, extra=[])


if __name__ == "__main__":
    sys.exit(main())
