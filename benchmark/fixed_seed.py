"""Fixed-seed runs of every training script, now and at another git revision, compared value for value.

Usage:
    python benchmark/fixed_seed.py --rev HEAD~1                 # every script: this tree against HEAD~1
    python benchmark/fixed_seed.py --rev main --scripts vsop_continuous.py ppo_envpool.py
    python benchmark/fixed_seed.py --record before/             # keep this tree's values ...
    python benchmark/fixed_seed.py --against before/            # ... and compare a later tree with them

A change that should change no number (a refactor, a new flag left at its default) shows it here: each script
runs a short fixed-seed command of its family (a few iterations on a real env, one torch thread, uncompiled),
and every scalar it logs to TensorBoard (episodic returns, losses, learning rate; not the timings and SPS,
which the machine decides) is compared exactly, step by step; a tag that only this tree logs (a new
diagnostic) is named, not counted as a difference. With --rev, the scripts of that revision
(`git show REV:SCRIPT`, each a file of its own) run from a temporary folder beside this tree's. Exit code 0
when every script gives the same values, 1 when one differs (its first differing value is printed), 2 on bad
input.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
from pathlib import Path

if __package__ in (None, ""):  # run as a file: make the `benchmark` package importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmark.common import TRAINING_SCRIPTS, ArgumentParser, UsageError, child_env, exit_on_usage_error

ROOT = Path(__file__).resolve().parent.parent
COMMON = ["--seed", "3", "--no-compile", "--no-cuda", "--no-progress", "--torch-threads", "1"]
# a few iterations of each family on a real env, small enough to take seconds
SHORT_MLP = ["--num-envs", "1", "--num-steps", "256", "--num-minibatches", "4", "--update-epochs", "2"]
FAMILY_FLAGS = {  # one env where the defaults differ (the discrete scripts' Table 7 defaults take 4 to 16)
    "continuous": ["--env-id", "Hopper-v4", *SHORT_MLP],
    "discrete": ["--env-id", "CartPole-v1", *SHORT_MLP],
    "envpool": ["--env-id", "Hopper-v4", "--num-envs", "16", "--num-steps", "16", "--num-minibatches", "4"],
    "procgen": ["--env-id", "bossfight", "--num-envs", "4", "--num-steps", "32", "--num-minibatches", "2"],
}
FAMILY_FLAGS["envpool"] += ["--env-threads", "1"]
FAMILY_FLAGS["procgen"] += ["--update-epochs", "1"]
BUDGET = {"continuous": 1024, "discrete": 1024, "envpool": 1024, "procgen": 384}
# the scripts' own timings and speeds: not the algorithm's numbers
SKIPPED_TAGS = ("charts/SPS", "time/")


def family(script: str) -> str:
    return Path(script).stem.rsplit("_", 1)[1]


def command(script: Path) -> list[str]:
    fam = family(script.name)
    flags = FAMILY_FLAGS[fam] + ["--total-timesteps", str(BUDGET[fam])]
    if fam != "procgen":  # a log line every iteration
        flags += ["--log-every", "1"]
    return [sys.executable, str(script), *flags, *COMMON]


def values(script: Path) -> dict[str, list[list[float]]]:
    """{tag: [[step, value], ...]} of every scalar the script's short run logged."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    with tempfile.TemporaryDirectory() as cwd:
        result = subprocess.run(command(script), cwd=cwd, env=child_env(1), capture_output=True, text=True)
        if result.returncode != 0:
            raise UsageError(f"{script.name} exited {result.returncode}: {result.stderr.strip()[-500:]}")
        (run_dir,) = (Path(cwd) / "runs").iterdir()
        events = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
        events.Reload()
        return {
            tag: [[e.step, e.value] for e in events.Scalars(tag)]
            for tag in sorted(events.Tags()["scalars"])
            if not tag.startswith(SKIPPED_TAGS)
        }


def first_difference(a: dict, b: dict) -> str | None:
    """The first of b's values that a does not log the same; a tag of a's alone is new, not a difference."""
    if set(b) - set(a):
        return f"tags no longer logged: {sorted(set(b) - set(a))}"
    for tag in b:
        if len(a[tag]) != len(b[tag]):
            return f"{tag}: {len(a[tag])} values against {len(b[tag])}"
        for (step, x), (step_b, y) in zip(a[tag], b[tag]):
            if (step, x) != (step_b, y):
                return f"{tag} at step {step}: {x!r} against {y!r} (step {step_b})"
    return None


def scripts_of(names: list[str] | None) -> list[str]:
    every = TRAINING_SCRIPTS
    for name in names or []:
        if name not in every:
            raise UsageError(f"{name} is not a training script at the repository root")
    return names or every


@exit_on_usage_error
def main(argv: list[str] | None = None) -> int:
    p = ArgumentParser(description=__doc__)
    p.add_argument("--scripts", nargs="+", help="training scripts at the repository root (default: all)")
    side = p.add_mutually_exclusive_group(required=True)
    side.add_argument("--rev", help="a git revision whose scripts to compare with")
    side.add_argument("--record", type=Path, help="write this tree's values to this folder (one JSON per script)")
    side.add_argument("--against", type=Path, help="compare with the values --record wrote")
    args = p.parse_args(argv)
    scripts = scripts_of(args.scripts)
    if args.against is not None and not args.against.is_dir():
        raise UsageError(f"--against: {args.against} is not a folder")
    differing = 0
    with tempfile.TemporaryDirectory() as old_tree:
        for name in scripts:
            ours = values(ROOT / name)
            if args.record is not None:
                args.record.mkdir(parents=True, exist_ok=True)
                (args.record / f"{name}.json").write_text(json.dumps(ours))
                print(f"{name}: recorded {sum(map(len, ours.values()))} values of {len(ours)} tags")
                continue
            if args.rev is not None:
                shown = subprocess.run(["git", "show", f"{args.rev}:{name}"], cwd=ROOT, capture_output=True, text=True)
                if shown.returncode != 0:
                    raise UsageError(f"--rev {args.rev}: {shown.stderr.strip()}")
                old_script = Path(old_tree) / name
                old_script.write_text(shown.stdout)
                theirs = values(old_script)
            else:
                saved = args.against / f"{name}.json"
                if not saved.is_file():
                    raise UsageError(f"--against: {saved} not found (record it with --record)")
                theirs = json.loads(saved.read_text())
            difference = first_difference(ours, theirs)
            count, new = sum(map(len, theirs.values())), sorted(set(ours) - set(theirs))
            same = f"identical ({count} values of {len(theirs)} tags)" + (
                f"; new tags: {', '.join(new)}" if new else ""
            )
            print(f"{name}: " + (difference or same))
            differing += difference is not None
    if args.record is None:
        print(f"{len(scripts) - differing} of {len(scripts)} scripts give identical values")
    return 1 if differing else 0


if __name__ == "__main__":
    sys.exit(main())
