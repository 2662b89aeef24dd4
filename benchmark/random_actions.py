"""A training script's own vector env stepped with random actions: the speed its training loop can approach.

Usage:
    python benchmark/random_actions.py --env-id Hopper-v4 --total-timesteps 40000
    python benchmark/random_actions.py --env-id Hopper-v4 --script vsop_continuous.py -- --num-envs 8 --async-envs
    # a script's SPS against its env alone, interleaved (see sps.py):
    python benchmark/sps.py --env-id Hopper-v4 --total-timesteps 40000 \\
        --commands "a3c_continuous.py --no-cuda --torch-threads 1" benchmark/random_actions.py

The env is the one `--script` (default a3c_continuous.py) trains on, built by
that script's own `make_envs` from its own flags (those after `--`, parsed as
the script parses them, so a `--config` or `--num-envs` counts), wrappers and
observation and reward normalisation included; each step takes an action drawn
uniformly from the action box, and nothing else happens: no network, no
tensors, no update.

It follows the training scripts' contract as far as sps.py needs it: it names
its run folder on stdout (`... run folder runs/NAME ...`) and writes
`runs/{env_id}__{exp_name}__{seed}__{unix_time}/` with `charts/SPS` every
`--log-every` steps, so sps.py measures it exactly as it measures a script
(steps between the first and last points over the wall time between them).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a file: make the `benchmark` package importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmark.common import (
    ArgumentParser,
    UsageError,
    exit_on_usage_error,
    import_script,
    resolve_script,
    safe_filename,
    split_extra_args,
)


def action_space(env_id: str, num_envs: int):
    """The env's own action box, batched: the scripts' ClipAction wrapper widens the vector env's action
    space to the reals, where sampling would draw from a normal distribution, not uniformly from the box."""
    import gymnasium as gym

    probe = gym.make(env_id)
    space = gym.vector.utils.batch_space(probe.action_space, num_envs)
    probe.close()
    return space


@exit_on_usage_error
def main(argv: list[str] | None = None) -> int:
    own, script_flags = split_extra_args(sys.argv[1:] if argv is None else argv)
    p = ArgumentParser(prog="random_actions.py", description=__doc__)
    p.add_argument("--env-id", default="Hopper-v4")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--exp-name", default="random_actions")
    p.add_argument("--total-timesteps", type=int, default=40_000, help="env steps")
    p.add_argument("--log-every", type=int, default=2048, help="steps between charts/SPS points")
    p.add_argument("--script", default="a3c_continuous.py", help="whose env to step (at the repository root or a path)")
    args = p.parse_args(own)
    if args.total_timesteps < 1 or args.log_every < 1:
        raise UsageError("--total-timesteps and --log-every must be positive")
    script = resolve_script(args.script)
    module = import_script(script, f"_random_actions_{safe_filename(script.stem)}")
    try:
        script_args = module.parse_args(["--env-id", args.env_id, "--seed", str(args.seed), *script_flags])
        envs = module.make_envs(script_args, script_args.num_envs)
    except module.UsageError as e:
        raise UsageError(str(e)) from None
    from torch.utils.tensorboard import SummaryWriter

    actions = action_space(args.env_id, envs.num_envs)

    run_dir = Path("runs") / f"{args.env_id}__{args.exp_name}__{args.seed}__{int(time.time())}"
    n = envs.num_envs
    print(
        f"random_actions.py: {args.env_id} for {args.total_timesteps:,} steps | env of {script.name}"
        f" ({n} env{'s' if n > 1 else ''}) | run folder {run_dir}",
        flush=True,
    )
    writer = SummaryWriter(str(run_dir))
    envs.reset(seed=args.seed)
    actions.seed(args.seed)
    start, global_step, next_log = time.time(), 0, args.log_every
    while global_step < args.total_timesteps:
        envs.step(actions.sample())
        global_step += n
        if global_step >= next_log or global_step >= args.total_timesteps:
            writer.add_scalar("charts/SPS", int(global_step / (time.time() - start)), global_step)
            next_log += args.log_every
    sps = global_step / (time.time() - start)
    writer.close()
    envs.close()
    print(f"random_actions.py: {global_step:,} steps at {sps:.0f} SPS", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
