"""MinAtar with the discrete scripts: the minatar package's envs made as gymnax's (the ones the paper ran), the
configs/minatar/ presets (the paper's Table 5 and the authors' code), and a short real run on Breakout.

Importing the minatar package takes seconds (it imports seaborn, pandas and scipy), so one test makes MinAtar envs
(a pytest-xdist worker of their own would import it again): the envs' checks and the run share it.
"""

import dataclasses
import importlib.util
import math
import subprocess
import sys

import gymnasium as gym
import pytest
import torch

from benchmark.common import read_env_id
from tests.harness import ROOT, load_script, preset, run_dirs, run_in_process, scalars
from tests.test_continuous_runs import LOGGED

SCRIPTS = ["vsop_discrete", "ppo_discrete", "a3c_discrete", "dpo_discrete"]
# imported once, at collection
MODULES = {script: load_script(script) for script in SCRIPTS}
vsop = MODULES["vsop_discrete"]
PRESETS = ROOT / "configs" / "minatar"

# gymnax's MinAtar games: the number of actions of their minimal action set, the size of the flattened
# 10 x 10 x channels observation
GAMES = {"Asterix": (5, 400), "Breakout": (3, 400), "Freeway": (3, 700), "SpaceInvaders": (4, 600)}

# the paper's Table 5 (MinAtar): what all four columns share, then each method's own
TABLE_5 = dict(num_envs=128, gamma=0.99, activation="relu", ent_coef=0.01)
TABLE_5 = {
    "vsop": dict(TABLE_5, learning_rate=7.5e-4, num_steps=32, gae_lambda=0.82, num_minibatches=16, update_epochs=9),
    "ppo": dict(TABLE_5, learning_rate=9e-4, num_steps=64, gae_lambda=0.7, num_minibatches=8, update_epochs=10),
    # docs/differences.md: "GAE lambda" of configs/minatar/a3c.toml: the table's 0.87, not a3c_minatar.py's 0.866
    "a3c": dict(TABLE_5, learning_rate=7e-4, num_steps=4, gae_lambda=0.87, num_minibatches=2, update_epochs=1),
    "dpo": dict(TABLE_5, learning_rate=1e-3, num_steps=16, gae_lambda=0.7, num_minibatches=8, update_epochs=6),
}
TABLE_5["vsop"].update(max_grad_norm=2.8, width=512)
TABLE_5["ppo"].update(max_grad_norm=1.9, width=512, clip_coef=0.2)
TABLE_5["a3c"].update(max_grad_norm=1.3, width=512)
TABLE_5["dpo"].update(max_grad_norm=0.4, width=256, clip_coef=0.2)
# what Table 5 leaves out, from the authors' {vsop,ppo,a3c,dpo}_minatar.py and their tune_*_minatar.py
AUTHORS = dict(total_timesteps=10_000_000, anneal_lr=True, adam_eps=1e-5, norm_obs=False, norm_reward=False)
AUTHORS = {
    # their VSOP's and A3C's VF_COEF 0.5 weighs mean((V - R)^2): 1.0 on the script's 0.5 * mean((V - R)^2)
    "vsop": dict(AUTHORS, vf_coef=1.0, dropout_rate=0.0, spectral_norm=False, num_weight_decay=math.inf),
    "ppo": dict(AUTHORS, vf_coef=0.5, norm_adv=True, clip_vloss=True),
    "a3c": dict(AUTHORS, vf_coef=1.0, optimizer="adam"),
    # dpo_minatar.py clips the value loss whatever CLIP_VLOSS says
    "dpo": dict(AUTHORS, vf_coef=0.5, norm_adv=True, clip_vloss=True, alpha=2.0, beta=0.6),
}


def make_args(module, **overrides):
    return dataclasses.replace(module.Args(progress=False, cuda=False), **overrides)


@pytest.mark.parametrize("method", TABLE_5)
def test_each_preset_is_table_5_and_the_authors_code(method):
    module = MODULES[f"{method}_discrete"]
    values = preset(module, PRESETS / f"{method}.toml")
    assert values == TABLE_5[method] | AUTHORS[method]
    module.validate_args(make_args(module, **values))  # the env id aside, which would import minatar


def test_a_minatar_id_without_the_package_is_a_one_line_error(monkeypatch):
    monkeypatch.delitem(gym.registry, "MinAtar/Breakout-v1", raising=False)
    find_spec = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "minatar" else find_spec(name, *a)
    )
    message = "MinAtar/Breakout-v1 needs the minatar package: pip install minatar"
    with pytest.raises(vsop.UsageError) as error:
        vsop.validate_args(make_args(vsop, env_id="MinAtar/Breakout-v1"))
    assert str(error.value) == message


@pytest.mark.slow
def test_the_envs_are_gymnax_s_and_a_short_run_of_the_vsop_preset_on_breakout(tmp_path, capsys):
    """docs/differences.md: "MinAtar envs". The minatar package's MinAtar/{game}-v1 with gymnax's settings: the
    minimal action set, no sticky actions, episodes cut at 1000 steps (Freeway ends its own at 2500). Then
    configs/minatar/vsop.toml on MinAtar/Breakout-v1 with 4 envs: two iterations, the usual tags, an evaluation
    episode; the run folder is runs/MinAtar_Breakout-v1__..., in runs/ itself as every run's."""
    for game, (num_actions, obs_dim) in GAMES.items():
        args = make_args(vsop, env_id=f"MinAtar/{game}-v1", norm_obs=False, norm_reward=False)
        vsop.validate_args(args)
        envs = vsop.make_envs(args, 2)
        assert envs.single_action_space == gym.spaces.Discrete(num_actions)
        assert envs.single_observation_space.shape == (obs_dim,)
        obs, _ = envs.reset(seed=1)
        assert obs.shape == (2, obs_dim) and set(obs.flatten().tolist()) <= {0, 1} and obs.any()
        for env in envs.envs:
            assert env.unwrapped.game.sticky_action_prob == 0.0  # the package's default: 0.1
            assert env.spec.max_episode_steps == (None if game == "Freeway" else 1000)
        envs.close()

    steps = 2 * 4 * 32
    flags = ["--config", str(PRESETS / "vsop.toml"), "--env-id", "MinAtar/Breakout-v1", "--num-envs", "4"]
    flags += ["--total-timesteps", str(steps), "--no-compile", "--no-cuda", "--no-progress"]
    flags += ["--log-every", str(steps // 2), "--eval-episodes", "1"]
    assert run_in_process(vsop, flags, tmp_path) == 0
    out = capsys.readouterr().out
    assert f"iteration 2/2, global_step={steps}" in out and "eval: mean episodic_return=" in out
    (run_dir,) = run_dirs(tmp_path)
    assert run_dir.name.startswith("MinAtar_Breakout-v1__vsop__1__")
    assert read_env_id(run_dir) == "MinAtar/Breakout-v1"  # what report.py names the env by
    logged = scalars(run_dir)
    assert LOGGED <= set(logged)
    assert [step for step, _ in logged["charts/learning_rate"]] == [steps // 2, steps]
    assert all(math.isfinite(v) for _, v in logged["losses/policy_loss"] + logged["losses/value_loss"])
    assert all(r >= 0 for _, r in logged["charts/episodic_return"])  # a brick is +1, nothing is negative
    state = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    assert state["global_step"] == steps and state["args"]["env_id"] == "MinAtar/Breakout-v1"
    assert state["args"]["width"] == 512 and state["args"]["activation"] == "relu"

    # load_policy in a fresh process, where nothing has registered the package's ids yet
    code = f"import vsop_discrete; p = vsop_discrete.load_policy({str(run_dir)!r}); print(p([[0.0] * 400] * 3).shape)"
    loaded = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert loaded.returncode == 0 and loaded.stdout.strip() == "(3,)", loaded.stderr[-2000:]
