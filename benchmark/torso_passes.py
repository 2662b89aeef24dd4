"""The cost of a second torso pass in vsop_procgen.py's update: one minibatch step (forward, loss, backward)
with one pass through the IMPALA torso (what the script does: log pi, the entropy and V from one pass) against
two passes (one for the actor's head, one for the critic's, as the authors' code), on the CPU.

Usage:
    python benchmark/torso_passes.py [--minibatch 256] [--repeats 10]

The two variants alternate, so that a change in the machine's load hits both alike; the medians and their
ratio are printed. A second pass would run the spectral norm's power iteration in place under the first pass's
graph, so both variants read u and v as copies, as torch's spectral_norm parametrisation does in training mode.
"""

import dataclasses
import sys
import time
from pathlib import Path

import torch
import torch.nn.functional as F

if __package__ in (None, ""):  # run as a file: make the `benchmark` package and the scripts importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import vsop_procgen as vsop  # noqa: E402
from benchmark.common import ArgumentParser, exit_on_usage_error  # noqa: E402


@exit_on_usage_error
def main(argv: list[str] | None = None) -> int:
    parser = ArgumentParser(prog="torso_passes.py", description=__doc__)
    parser.add_argument("--minibatch", type=int, default=256, help="observations in the minibatch")
    parser.add_argument("--repeats", type=int, default=10, help="timed steps of each variant")
    cli = parser.parse_args(argv)
    torch.set_num_threads(1)
    vsop.SpectralNorm.sigma = lambda self: torch.dot(self.u.clone(), torch.mv(self.layer.weight, self.v.clone()))
    torch.manual_seed(0)
    args = dataclasses.replace(vsop.Args(progress=False, cuda=False))
    agent = vsop.Agent(15, args).train()
    n = cli.minibatch
    obs = torch.randint(0, 256, (n, 3, 64, 64), dtype=torch.uint8)
    actions, advantages, returns = torch.randint(0, 15, (n,)), torch.randn(n), torch.randn(n)

    def one_pass() -> torch.Tensor:
        logprob, entropy, value = agent.log_prob_entropy_value(obs, actions)
        return vsop.vsop_loss(logprob, entropy, value, advantages, returns, args)[0]

    def two_passes() -> torch.Tensor:
        log_probs = F.log_softmax(agent.actor(agent.features(obs)), dim=-1)
        entropy = -(log_probs.exp() * log_probs).sum(-1)
        logprob = log_probs.gather(-1, actions.unsqueeze(-1)).squeeze(-1)
        return vsop.vsop_loss(logprob, entropy, agent.get_value(obs), advantages, returns, args)[0]

    def step(loss_fn) -> float:
        start = time.perf_counter()
        for p in agent.parameters():
            p.grad = None
        loss_fn().backward()
        return time.perf_counter() - start

    variants = {"one pass": one_pass, "two passes": two_passes}
    for fn in variants.values():  # warm-up
        step(fn)
    times = {name: [] for name in variants}
    for _ in range(cli.repeats):
        for name, fn in variants.items():
            times[name].append(step(fn))
    median = {name: sorted(t)[len(t) // 2] for name, t in times.items()}
    print(
        f"minibatch {n}: one pass {median['one pass'] * 1000:.0f} ms, two passes {median['two passes'] * 1000:.0f} ms, "
        f"ratio {median['two passes'] / median['one pass']:.2f}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
