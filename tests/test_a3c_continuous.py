"""Tests of a3c_continuous.py: its loss, its returns, its optimiser, and the asynchronous workers end to end.

The pieces it shares with the family (env factory, GAE, rollout, update, plumbing) are the same code
(tests/test_script_family.py) and are tested in tests/test_vsop_continuous.py; one optimised iteration is
compared with a plain one in tests/test_equivalence.py.
"""

import dataclasses
import re
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from tests.harness import ROOT, load_script, run_dirs, run_in_process, run_script, scalars, script_env

a3c = load_script("a3c_continuous")
FAST = ["--env-id", "Hopper-v4", "--no-compile", "--no-cuda", "--no-progress"]


def make_args(**overrides):
    return dataclasses.replace(a3c.Args(progress=False, cuda=False), **overrides)


def test_defaults_are_the_table_3_a3c_column():
    table_3 = {
        **dict(total_timesteps=3_000_000, num_envs=1, num_steps=5, learning_rate=7e-4, anneal_lr=True),
        **dict(adam_eps=3e-6, gamma=0.99, gae_lambda=1.0, num_minibatches=1, update_epochs=1, ent_coef=0.0),
        **dict(vf_coef=0.5, max_grad_norm=0.5, norm_obs=True, norm_reward=True, width=64, activation="tanh"),
    }
    # docs/differences.md, a3c_continuous.py, value-loss coefficient: Table 3's 0.5
    args = a3c.Args()
    assert {key: getattr(args, key) for key in table_3} == table_3
    assert args.num_workers == 1  # synchronous, as the paper's numbers were made
    assert not hasattr(args, "dropout_rate") and not hasattr(args, "spectral_norm")


def test_every_script_compiles_by_default():
    """docs/speed.md, "When --compile pays on a CPU": compiled, even A3C's 5-step updates run faster there."""
    defaults = {path.stem: load_script(path.stem).Args(progress=False).compile for path in ROOT.glob("*_*.py")}
    assert len(defaults) == 16 and all(defaults.values()), defaults


def test_loss_is_the_plain_policy_gradient_on_a_hand_made_batch():
    logprob = torch.tensor([-1.0, -2.0, -0.5, -3.0], requires_grad=True)
    entropy = torch.tensor([1.0, 1.0, 2.0, 2.0])
    value = torch.tensor([0.0, 1.0, 2.0, 3.0])
    advantages = torch.tensor([2.0, -1.0, 0.5, -4.0])
    returns = torch.ones(4)
    loss, pg, v, ent = a3c.a3c_loss(logprob, entropy, value, advantages, returns, make_args(ent_coef=0.1))
    expected_pg = -(2.0 * -1.0 + -1.0 * -2.0 + 0.5 * -0.5 + -4.0 * -3.0) / 4  # -mean(A log pi) = -2.9375
    expected_v = 0.5 * (1 + 0 + 1 + 4) / 4
    assert pg.item() == pytest.approx(expected_pg) and v.item() == pytest.approx(expected_v)
    assert loss.item() == pytest.approx(expected_pg - 0.1 * 1.5 + 0.5 * expected_v)
    pg.backward()
    # every sample's gradient is -A / n, negative advantages included (VSOP's ReLU would zero them)
    assert logprob.grad.tolist() == pytest.approx([-0.5, 0.25, -0.125, 1.0])


def test_lambda_one_gives_n_step_returns():
    """GAE with lambda 1 on a 5-step rollout: R_t = r_t + g r_{t+1} + ... + g^(T-t) V(s_T), cut at episode ends."""
    gamma = 0.9
    rewards = np.array([[1.0], [2.0], [3.0], [4.0], [5.0]])
    values = np.array([[0.5], [1.0], [-1.0], [2.0], [0.0]])
    dones = np.array([[0.0], [1.0], [0.0], [0.0], [0.0]])  # the episode ends at step 1, terminated
    bootstrap = 10.0  # V of the state after the last step
    next_values = np.array([[1.0], [0.0], [2.0], [0.0], [bootstrap]])  # V(s_{t+1}), 0 after the end
    advantages = a3c.gae(rewards, values, next_values, dones, gamma, 1.0)
    returns = advantages + values
    by_hand = [
        1.0 + 0.9 * 2.0,  # the episode ends at step 1: no bootstrap
        2.0,
        3.0 + 0.9 * 4.0 + 0.81 * 5.0 + 0.729 * bootstrap,
        4.0 + 0.9 * 5.0 + 0.81 * bootstrap,
        5.0 + 0.9 * bootstrap,
    ]
    assert returns[:, 0] == pytest.approx(by_hand)


@pytest.mark.slow
def test_rmsprop_with_the_table_s_epsilon():
    args = make_args()
    assert args.optimizer == "rmsprop"
    optimizer = a3c.make_optimizer(a3c.Agent(3, 1, args), args)
    assert type(optimizer) is torch.optim.RMSprop
    group = optimizer.param_groups[0]
    assert (group["lr"], group["eps"], group["alpha"], group["momentum"], group["centered"]) == (
        7e-4,
        3e-6,
        0.99,
        0,
        False,
    )
    assert (group["weight_decay"], group["foreach"]) == (0, True)


def test_adam_with_the_given_epsilon():
    args = make_args(optimizer="adam", adam_eps=1e-5, learning_rate=5.5e-4)
    optimizer = a3c.make_optimizer(a3c.Agent(3, 1, args), args)
    assert type(optimizer) is torch.optim.Adam
    group = optimizer.param_groups[0]
    assert (group["lr"], group["eps"], group["betas"], group["weight_decay"]) == (5.5e-4, 1e-5, (0.9, 0.999), 0)
    assert (group["amsgrad"], group["fused"]) == (False, True)


def test_an_unknown_optimizer_is_refused_by_the_command_line(capsys):
    with pytest.raises(SystemExit) as exit_:
        a3c.parse_args(["--optimizer", "sgd"])
    assert exit_.value.code == 2 and "sgd" in capsys.readouterr().err


@pytest.mark.parametrize("optimizer", ["rmsprop", "adam"])
def test_shared_optimizer_state_is_the_state_of_a_first_step(optimizer):
    """share_optimizer_state creates what the optimiser's first step creates, so a step from it is a first step."""
    args = make_args(optimizer=optimizer)
    torch.manual_seed(0)
    agents = [a3c.Agent(3, 2, args) for _ in range(2)]
    agents[1].load_state_dict(agents[0].state_dict())
    optimizers = [a3c.make_optimizer(agent, args) for agent in agents]
    a3c.share_optimizer_state(optimizers[1])
    assert all(v.is_shared() for s in optimizers[1].state.values() for v in s.values())
    for step in range(2):
        for agent in agents:
            for p in agent.parameters():
                p.grad = torch.full_like(p, 1.0 + step)
        for optimizer_ in optimizers:
            optimizer_.step()
    for (name, a), b in zip(agents[0].state_dict().items(), agents[1].state_dict().values()):
        assert torch.equal(a, b), name
    plain, shared = optimizers[0].state_dict()["state"], optimizers[1].state_dict()["state"]
    assert all(plain[i].keys() == shared[i].keys() for i in plain)
    assert all(torch.equal(plain[i][k], shared[i][k]) for i in plain for k in plain[i])
    # the shared tensors are the ones updated in place, which is what the workers see
    assert all(v.is_shared() for s in optimizers[1].state.values() for v in s.values())


def test_worker_statistics_split_and_merge_a_checkpoint_s():
    stats = {"obs_rms": ["w0e0", "w0e1", "w1e0", "w1e1"], "return_rms": [0, 1, 2, 3]}
    parts = [a3c.worker_statistics(stats, w, 2) for w in range(2)]
    assert parts[1] == {"obs_rms": ["w1e0", "w1e1"], "return_rms": [2, 3]}
    assert a3c.env_statistics(a3c.WorkerEnvs(parts), a3c.Args()) == stats  # what a checkpoint keeps, as of one env
    # statistics of a synchronous run (one env): every worker starts from them
    assert a3c.worker_statistics({"obs_rms": ["sync"]}, 1, 1) == {"obs_rms": ["sync"]}


@pytest.mark.slow
def test_synchronous_logs_and_checkpoints_are_paced_in_steps(tmp_path, capsys):
    """5-step iterations: scalars every --log-every steps (and at the end), not at each of the 200 iterations."""
    assert run_in_process(a3c, [*FAST, "--total-timesteps", "1000", "--log-every", "250"], tmp_path) == 0
    (run_dir,) = run_dirs(tmp_path)
    logged = scalars(run_dir)
    assert [step for step, _ in logged["charts/learning_rate"]] == [250, 500, 750, 1000]
    assert [step for step, _ in logged["charts/SPS"]] == [250, 500, 750, 1000]  # SPS from iteration 1 on
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("iteration ")]
    assert [line.split(",")[0] for line in lines] == [f"iteration {i}/200" for i in (50, 100, 150, 200)]
    state = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert (state["iteration"], state["global_step"]) == (200, 1000)
    # RMSprop's statistics cannot go on as Adam's: a resume that changes the optimiser is refused, the run kept
    with pytest.raises(a3c.UsageError, match="trains with --optimizer rmsprop, whose state does not carry over to"):
        run_in_process(a3c, ["--resume", str(run_dir), "--optimizer", "adam", "--total-timesteps", "2000"], tmp_path)
    assert torch.load(run_dir / "checkpoint.pt", weights_only=False)["global_step"] == 1000


def workers_line(stdout: str) -> list[int]:
    """The iterations of each worker, from 'the workers ran A + B = N iterations of 5 steps'."""
    (match,) = re.findall(r"the workers ran ([\d + ]+) = (\d+) iterations", stdout)
    counts = [int(n) for n in match[0].split(" + ")]
    assert sum(counts) == int(match[1])
    return counts


@pytest.mark.slow
def test_asynchronous_workers_share_one_model_stop_on_sigterm_and_resume(tmp_path):
    # docs/differences.md, a3c_continuous.py --num-workers N: Hogwild on the shared model
    """Two workers, stopped by SIGTERM after their first checkpoint, then resumed to the end of a new budget."""
    flags = [*FAST, "--num-workers", "2", "--total-timesteps", "1000000", "--checkpoint-every", "500"]
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / "a3c_continuous.py"), *flags, "--log-every", "250"],
        cwd=tmp_path,
        env=script_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.time() + 120
    while not list(tmp_path.glob("runs/*/checkpoint.pt")) and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == a3c.EXIT_STOPPED, err[-3000:]  # every worker stopped, a checkpoint written
    assert "Traceback" not in err and "2 asynchronous workers (Hogwild) on the CPU" in out
    (run_dir,) = run_dirs(tmp_path)
    (stopped_at,) = map(int, re.findall(r"stopped at global_step=(\d+); checkpoint saved", out))
    assert sum(workers_line(out)) * 5 == stopped_at  # the workers' iterations add up to the global step
    state = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert (state["global_step"], state["iteration"]) == (stopped_at, stopped_at // 5)
    assert len(state["env_statistics"]["obs_rms"]) == 2 and state["args"]["num_workers"] == 2

    end = stopped_at + 1000
    folder = f"runs/{run_dir.name}"
    resumed = run_script(
        "a3c_continuous", "--resume", folder, "--total-timesteps", str(end), "--save-model", cwd=tmp_path
    )
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert f"resuming {folder} at global_step={stopped_at}" in resumed.stdout
    counts = workers_line(resumed.stdout)
    assert len(counts) == 2 and all(n > 0 for n in counts) and sum(counts) == 200  # both ran the 200 left
    # the workers end their iterations out of order; the progress shows the furthest one, never going back
    shown = [int(n) for n in re.findall(r"^iteration (\d+)/", resumed.stdout, re.M)]
    assert shown and shown == sorted(shown) and shown[-1] == end // 5
    assert resumed.stdout.splitlines()[-1].startswith(f"finished at global_step={end}, mean_return(last 20)=")
    logged = scalars(run_dir)
    steps = [step for step, _ in logged["charts/learning_rate"]]
    assert steps == sorted(set(steps)) and steps[-1] == end and all(s % 250 == 0 for s in steps[:-1])
    episodes = [step for step, _ in logged["charts/episodic_return"]]
    assert len(set(episodes)) == len(episodes) and all(0 < s <= end for s in episodes)  # one global step count

    state = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert (state["iteration"], state["global_step"]) == (end // 5, end)
    # both workers applied their updates to the shared parameters and the shared RMSprop statistics
    # (lock-free: a rare lost increment of the shared step count is possible, hence not ==)
    assert stopped_at // 5 + max(counts) < state["optimizer"]["state"][0]["step"].item() <= end // 5
    # each worker's envs kept normalisation statistics of their own
    first, second = state["env_statistics"]["obs_rms"]
    assert first.count > 1 and second.count > 1 and not np.array_equal(first.mean, second.mean)
    # the shared model learned: it is not the initial model of this seed
    torch.manual_seed(1)
    initial = a3c.Agent(11, 3, make_args()).state_dict()
    model = torch.load(run_dir / "model.pt", weights_only=False)["agent"]
    assert all(not torch.equal(initial[name], model[name]) for name in initial)
