"""Planted bugs: would the tests notice a broken algorithm?

Each mutation below replaces one exact piece of an algorithm's code in one script (a ReLU removed, a clamp
dropped, a default flipped, ...). For each, in a temporary copy of the repository (its git-tracked files),
the script is mutated, the behavioural tests chosen for that mutation run (never tests/test_script_family.py,
which compares the scripts' text and so notices any change to a shared piece), and the script is put back.
A mutation is caught when a test fails; the table names the first test that failed.

Usage:
    python benchmark/mutate.py                          # every mutation (slow: up to minutes each)
    python benchmark/mutate.py --script ppo_procgen.py  # one script's
    python benchmark/mutate.py --only "ratio not clamped" "relu removed"
    python benchmark/mutate.py --list

Slow and optional: CI does not run it (tests/benchmark/test_mutate.py tests how a mutation is applied).
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FAMILY_TEST = "tests/test_script_family.py"


@dataclasses.dataclass(frozen=True)
class Mutation:
    script: str  # file name at the repository root
    name: str
    old: str  # an exact piece of the script, found exactly once
    new: str
    tests: tuple[str, ...]  # pytest arguments: the behavioural tests that should catch it


PROCGEN_ALGORITHM = ("tests/test_procgen_algorithm.py",)


def equivalence(script: str) -> tuple[str, ...]:
    return ("tests/test_equivalence.py", "-k", script.removesuffix(".py"))


MUTATIONS = [
    # vsop_procgen.py
    Mutation(
        "vsop_procgen.py",
        "relu removed",
        "weight = F.relu(advantages) if args.relu_advantage else advantages",
        "weight = advantages",
        PROCGEN_ALGORITHM,
    ),
    Mutation(
        "vsop_procgen.py",
        "values in the other mode",
        "        agent.train(args.posterior_values)",  # in rollout_and_advantages, not shift_value_bias
        "        agent.train(not args.posterior_values)",
        PROCGEN_ALGORITHM,
    ),
    Mutation(
        "vsop_procgen.py",
        "entropy sign flipped",
        "loss = pg_loss - args.ent_coef * entropy_loss + args.vf_coef * v_loss",
        "loss = pg_loss + args.ent_coef * entropy_loss + args.vf_coef * v_loss",
        PROCGEN_ALGORITHM,
    ),
    Mutation(
        "vsop_procgen.py",
        "spectral norm off",
        "SpectralNorm(dense) if args.spectral_norm else dense,",
        "dense,",
        PROCGEN_ALGORITHM,
    ),
    Mutation(
        "vsop_procgen.py",
        "value coefficient ignored",
        "loss = pg_loss - args.ent_coef * entropy_loss + args.vf_coef * v_loss",
        "loss = pg_loss - args.ent_coef * entropy_loss + v_loss",
        PROCGEN_ALGORITHM,
    ),
    # ppo_procgen.py
    Mutation(
        "ppo_procgen.py",
        "ratio not clamped",
        "clipped_ratio = ratio.clamp(1 - args.clip_coef, 1 + args.clip_coef)",
        "clipped_ratio = ratio",
        PROCGEN_ALGORITHM,
    ),
    Mutation("ppo_procgen.py", "no advantage normalisation", "if args.norm_adv:", "if False:", PROCGEN_ALGORITHM),
    Mutation("ppo_procgen.py", "value loss unclipped", "if args.clip_vloss:", "if False:", PROCGEN_ALGORITHM),
    Mutation(
        "ppo_procgen.py",
        "entropy sign flipped",
        "loss = pg_loss - args.ent_coef * entropy_loss + args.vf_coef * v_loss",
        "loss = pg_loss + args.ent_coef * entropy_loss + args.vf_coef * v_loss",
        PROCGEN_ALGORITHM,
    ),
    Mutation(
        "ppo_procgen.py",
        "ratio of the new policy to itself",
        "logratio = logprob - old_logprob",
        "logratio = logprob - logprob.detach()",
        PROCGEN_ALGORITHM,
    ),
    Mutation(
        "ppo_procgen.py",
        "lr annealing on",
        "anneal_lr: bool = False",
        "anneal_lr: bool = True",
        ("tests/test_procgen.py", "-k", "defaults or config"),
    ),
    # vsop_continuous.py
    Mutation(
        "vsop_continuous.py",
        "relu removed",
        "weight = F.relu(advantages) if args.relu_advantage else advantages",
        "weight = advantages",
        ("tests/test_vsop_continuous.py", "-k", "loss or negative"),
    ),
    Mutation(
        "vsop_continuous.py",
        "weight decay coefficient changed",
        "weight_decay = (1 - args.dropout_rate) / (2 * args.num_weight_decay)",
        "weight_decay = (1 - args.dropout_rate) / (4 * args.num_weight_decay)",
        ("tests/test_equivalence.py", "-k", "vsop_continuous and (overrides1 or weight_decay)"),
    ),
    Mutation(
        "vsop_continuous.py",
        "values in the other mode",
        "on_episode)\n        batch.values, next_values = values_for_gae(",  # rollout_and_advantages'
        "on_episode)\n        agent.eval()\n        batch.values, next_values = values_for_gae(",
        equivalence("vsop_continuous.py"),
    ),
    Mutation(
        "vsop_continuous.py",
        "value bias shifted the wrong way",
        "agent.critic[-1].bias += float(discounted_returns.mean() - batch.values.mean())",
        "agent.critic[-1].bias -= float(discounted_returns.mean() - batch.values.mean())",
        ("tests/test_vsop_continuous.py", "-k", "value_bias or few_positive"),
    ),
    Mutation(
        "vsop_continuous.py",
        "value bias from lambda-returns",
        "discounted_returns = gae(batch.rewards, zeros, zeros, batch.dones, args.gamma, 1.0)",
        "discounted_returns = gae(batch.rewards, zeros, zeros, batch.dones, args.gamma, args.gae_lambda)",
        ("tests/test_vsop_continuous.py", "-k", "value_bias or few_positive"),
    ),
    Mutation(
        "vsop_continuous.py",
        "few-positive note on a streak of 1",
        "sum(few_positive) >= 0.9 * len(few_positive)",
        "sum(few_positive) >= 1",
        ("tests/test_vsop_continuous.py", "-k", "few_positive or 9_in_10"),
    ),
    # ppo_continuous.py
    Mutation(
        "ppo_continuous.py",
        "ratio not clamped",
        "clipped_ratio = ratio.clamp(1 - args.clip_coef, 1 + args.clip_coef)",
        "clipped_ratio = ratio",
        equivalence("ppo_continuous.py"),
    ),
    Mutation(
        "ppo_continuous.py",
        "entropy sign flipped",
        "loss = pg_loss - args.ent_coef * entropy_loss + args.vf_coef * v_loss",
        "loss = pg_loss + args.ent_coef * entropy_loss + args.vf_coef * v_loss",
        ("tests/test_ppo_continuous.py",),
    ),
    # dpo_continuous.py
    Mutation(
        "dpo_continuous.py",
        "drift sign flipped",
        "pg_loss = -(ratio * advantages - drift).mean()",
        "pg_loss = -(ratio * advantages + drift).mean()",
        ("tests/test_dpo.py",),
    ),
    Mutation(
        "dpo_continuous.py",
        "drift branches swapped",
        "        advantages >= 0,\n",
        "        advantages < 0,\n",
        ("tests/test_dpo.py",),
    ),
    Mutation(
        "dpo_continuous.py",
        "beta in alpha's branch",
        "args.alpha * torch.tanh(gain_pos / args.alpha)",
        "args.beta * torch.tanh(gain_pos / args.beta)",
        ("tests/test_dpo.py",),
    ),
    # vsppo_continuous.py
    Mutation(
        "vsppo_continuous.py",
        "ratio not clamped",
        "clipped_ratio = ratio.clamp(1 - args.clip_coef, 1 + args.clip_coef)",
        "clipped_ratio = ratio",
        equivalence("vsppo_continuous.py"),
    ),
    # a3c_continuous.py
    Mutation(
        "a3c_continuous.py",
        "relu added",
        "pg_loss = -(advantages * logprob).mean()",
        "pg_loss = -(advantages.clamp(min=0) * logprob).mean()",
        ("tests/test_a3c_continuous.py", "-k", "loss"),
    ),
    # rmpg_continuous.py
    Mutation(
        "rmpg_continuous.py",
        "spectral norm off",
        "    spectral_norm: bool = True",
        "    spectral_norm: bool = False",
        ("tests/test_rmpg_continuous.py", "-k", "defaults"),
    ),
    Mutation(
        "rmpg_continuous.py",
        "relu removed",
        "torch.prod(high - low) * F.relu(q - value[:, None])",
        "torch.prod(high - low) * (q - value[:, None])",
        ("tests/test_rmpg_continuous.py", "tests/test_equivalence.py", "-k", "quadrature or rmpg"),
    ),
    Mutation(
        "rmpg_continuous.py",
        "fresh uniform actions per state",
        "    shared = low + (high - low) * torch.rand(args.mc_samples, low.shape[-1], device=obs.device)\n"
        "    uniform = shared.expand(obs.shape[0], -1, -1)",
        "    uniform = low + (high - low) * torch.rand(obs.shape[0], args.mc_samples, low.shape[-1], "
        "device=obs.device)",
        ("tests/test_rmpg_continuous.py",),
    ),
]


def apply_mutation(source: str, mutation: Mutation) -> str:
    """The source with the mutation's piece replaced; the piece must occur exactly once."""
    count = source.count(mutation.old)
    if count != 1:
        where = "not found" if count == 0 else f"found {count} times"
        raise ValueError(f"{mutation.script}, {mutation.name!r}: its code is {where}; update the mutation")
    return source.replace(mutation.old, mutation.new)


def first_failure(output: str) -> str | None:
    """The first test pytest reports as failed (or errored) in its output."""
    match = re.search(r"^(?:FAILED|ERROR) (\S+)", output, re.MULTILINE)
    return match.group(1) if match else None


def copy_repository(destination: Path) -> None:
    """The git-tracked files of the repository, as they are in the working tree, under destination."""
    files = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
    for name in files.decode().split("\0"):
        if name and (ROOT / name).is_file():
            (destination / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, destination / name)


def run_mutation(copy: Path, mutation: Mutation, timeout: float) -> tuple[str, str]:
    """(result, first failed test) of one mutation, the copy restored afterwards."""
    path = copy / mutation.script
    original = path.read_text()
    path.write_text(apply_mutation(original, mutation))
    try:
        command = [sys.executable, "-m", "pytest", "-x", "-q", "-n", "0", "-p", "no:cacheprovider"]
        command += ["--ignore", FAMILY_TEST, *mutation.tests]
        try:
            proc = subprocess.run(command, cwd=copy, capture_output=True, text=True, timeout=timeout)
        except subprocess.TimeoutExpired:
            return "timed out", ""
        if proc.returncode == 0:
            return "missed", ""
        if proc.returncode == 1:
            return "caught", first_failure(proc.stdout) or "?"
        return f"error (pytest exit {proc.returncode})", first_failure(proc.stdout) or proc.stdout[-200:].strip()
    finally:
        path.write_text(original)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--script", nargs="*", help="only the mutations of these scripts")
    parser.add_argument("--only", nargs="*", help="only the mutations of these names")
    parser.add_argument("--list", action="store_true", help="list the mutations and exit")
    parser.add_argument("--timeout", type=float, default=900, help="seconds per mutation's tests")
    args = parser.parse_args(argv)
    chosen = [
        m for m in MUTATIONS if (not args.script or m.script in args.script) and (not args.only or m.name in args.only)
    ]
    if not chosen:
        print("error: no mutation matches --script / --only (see --list)", file=sys.stderr)
        return 2
    for m in chosen:  # every mutation applies to the scripts as they are, before anything runs
        try:
            apply_mutation((ROOT / m.script).read_text(), m)
        except ValueError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    if args.list:
        for m in chosen:
            print(f"{m.script}: {m.name}  (pytest {' '.join(m.tests)})")
        return 0
    print("| script | mutation | result | first test that failed |\n|---|---|---|---|", flush=True)
    missed = 0
    with tempfile.TemporaryDirectory(prefix="mutate-") as tmp:
        copy = Path(tmp)
        copy_repository(copy)
        for m in chosen:
            result, test = run_mutation(copy, m, args.timeout)
            missed += result != "caught"
            print(f"| `{m.script}` | {m.name} | {result} | {f'`{test}`' if test else ''} |", flush=True)
    return 1 if missed else 0


if __name__ == "__main__":
    sys.exit(main())
