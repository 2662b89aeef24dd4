"""Steps per second of the repository's training scripts against Stable-Baselines3 PPO set up like CleanRL's PPO.

Usage (the SB3 side needs the `sb3` extra):
    uv run --extra sb3 python benchmark/sps_vs_sb3.py
    uv run --extra sb3 python benchmark/sps_vs_sb3.py --repeats 5 --total-timesteps 40960
    uv run --extra sb3 python benchmark/sps_vs_sb3.py --scripts vsop_continuous.py ppo_continuous.py
    # vsop with 8 async envs against 1 env; 8 envs take 8x the steps per iteration,
    # so that variant gets its own budget of as many iterations:
    python benchmark/sps_vs_sb3.py --no-sb3 \\
        --vsop-variants "--num-envs 8 --async-envs --total-timesteps 163840"

Compared, interleaved as in sps.py (same measurement: env steps per second
from the end of the first iteration to the end of the last, read from the
wall times of the `charts/SPS` points each child wrote, so start-up and the
first iteration are left out for all of them):
  vsop, ppo, vsppo, a3c, rmpg
            the training scripts of the family at the repository root
            (vsop_continuous.py, ppo_continuous.py, vsppo_continuous.py,
            a3c_continuous.py, rmpg_continuous.py): by default every one of
            them that exists, or those given with `--scripts` (names at the
            repository root, or paths); each with its default hyperparameters,
            1 env, `--no-cuda`;
  sb3_ppo   benchmark/sb3_ppo.py: SB3 PPO with CleanRL's PPO settings (1 env,
            2048 steps per rollout, minibatches of 64, 10 epochs, 64x64 tanh
            nets, orthogonal init, VecNormalize, lr 3e-4, GAE lambda 0.95) on
            the CPU, in its own subprocess;
  vsop ...  one more vsop_continuous.py command per `--vsop-variants` entry
            (its flags added to vsop's).
Each child runs the same env for the same `--total-timesteps` (default 10
iterations of 2048 steps) with `--threads` torch/BLAS threads (default 1;
passed as OMP_NUM_THREADS/MKL_NUM_THREADS and as every script's `--torch-threads`).
Prints a markdown table of the median SPS over `--repeats` and each command's
ratio to SB3's (to the first command's with `--no-sb3`).
"""

from __future__ import annotations

import importlib.util
import shlex
import sys
from pathlib import Path

if __package__ in (None, ""):  # run as a file: make the `benchmark` package importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmark.common import ArgumentParser, UsageError, exit_on_usage_error, require_file, resolve_script
from benchmark.sps import Variant, add_common_args, check_common_args, run_and_print

ROOT = Path(__file__).resolve().parent.parent
# The family of training scripts, in the order they are timed.
FAMILY = ("vsop_continuous.py", "ppo_continuous.py", "vsppo_continuous.py", "a3c_continuous.py", "rmpg_continuous.py")
VSOP = ROOT / FAMILY[0]
SB3_PPO = Path(__file__).resolve().parent / "sb3_ppo.py"
SB3_LABEL = "sb3_ppo"


def family_scripts(root: Path | None = None) -> list[Path]:
    """The scripts of the family that exist at the repository root."""
    root = root or ROOT
    return [root / name for name in FAMILY if (root / name).is_file()]


def label_of(script: Path) -> str:
    return script.stem.removesuffix("_continuous")


def build_variants(
    vsop_variants: list[str], with_sb3: bool, threads: int = 1, scripts: list[Path] | None = None
) -> list[Variant]:
    """The scripts (default: the family's that exist), SB3 PPO, then the vsop variants."""
    scripts = family_scripts() if scripts is None else scripts
    if not scripts:
        raise UsageError(f"none of {', '.join(FAMILY)} is at {ROOT}; name scripts with --scripts")
    # Every script sets torch's thread count itself (vsop defaults to 1), so the cap is passed as a flag too.
    common = ("--no-cuda",) + (("--torch-threads", str(threads)) if threads > 0 else ())
    variants = [Variant(label_of(s), s, common) for s in dict.fromkeys(scripts)]
    if with_sb3:
        variants.append(Variant(SB3_LABEL, SB3_PPO, common))
    if vsop_variants:
        require_file(VSOP, "script")
    for flags in vsop_variants:
        if not flags.strip():
            raise UsageError("empty --vsop-variants entry")
        # Variant.parse checks the flags and makes file arguments absolute.
        variants.append(Variant.parse(f"{shlex.quote(str(VSOP))} {shlex.join(common)} {flags}", label=f"vsop {flags}"))
    if len({v.label for v in variants}) != len(variants):
        raise UsageError("two commands would have the same label: two scripts of one name, or a repeated variant")
    return variants


@exit_on_usage_error
def main(argv: list[str] | None = None) -> int:
    p = ArgumentParser(prog="sps_vs_sb3.py", description=__doc__)
    p.add_argument("--env-id", default="Hopper-v4", help="the env every command runs")
    p.add_argument(
        "--scripts",
        nargs="+",
        metavar="SCRIPT",
        help=f"training scripts to time (default: those of {', '.join(FAMILY)} that exist)",
    )
    p.add_argument(
        "--vsop-variants",
        nargs="+",
        default=[],
        metavar="FLAGS",
        help="more vsop commands to time, each a quoted string of flags, e.g. '--num-envs 8 --async-envs'",
    )
    p.add_argument("--no-sb3", action="store_true", help="time only the scripts and the vsop variants")
    add_common_args(p, total_default=10 * 2048)
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    check_common_args(args)
    with_sb3 = not args.no_sb3
    if with_sb3 and importlib.util.find_spec("stable_baselines3") is None:
        raise UsageError(
            "stable-baselines3 is not installed: run with `uv run --extra sb3 python benchmark/sps_vs_sb3.py`,"
            " or pass --no-sb3"
        )
    scripts = [resolve_script(s, ROOT) for s in args.scripts] if args.scripts else None
    variants = build_variants(args.vsop_variants, with_sb3, args.threads, scripts)
    return run_and_print(variants, args, extra=[], base=SB3_LABEL if with_sb3 else None)


if __name__ == "__main__":
    sys.exit(main())
