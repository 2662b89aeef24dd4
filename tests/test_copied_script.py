"""A training script copied alone into a folder of its own, as a user copies it into another repository: it runs
there with `uv run` (its PEP 723 block names what it needs) on an env of that folder (`module:EnvName-v0`, a copy
of tests/envs.py); renamed, it resumes and loads its own runs; its network edited, it refuses them naming the
parameters."""

import importlib.util
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from tests.harness import ROOT, load_script, run_in_process

SHORT = ["--num-steps", "256", "--num-minibatches", "4", "--update-epochs", "1", "--no-compile", "--no-cuda"]


def uv_run(folder, *args: str) -> subprocess.CompletedProcess:
    """`uv run SCRIPT ARGS` in folder, outside this project and its environment, as a user runs a copied file."""
    env = {k: v for k, v in os.environ.items() if k not in ("VIRTUAL_ENV", "PYTHONPATH", "UV_PROJECT_ENVIRONMENT")}
    command = [shutil.which("uv") or "uv", "run", "--quiet", *args, "--no-progress"]
    return subprocess.run(command, cwd=folder, env=env, capture_output=True, text=True, timeout=900)


@pytest.mark.slow
# loading the policy here imports my_envs, which registers again the ids tests/envs.py registered in this process
@pytest.mark.filterwarnings("ignore:.*Overriding environment:UserWarning")
def test_a_copied_renamed_script_runs_resumes_loads_and_refuses_an_edited_network(tmp_path, monkeypatch, capsys):
    shutil.copy(ROOT / "tests" / "envs.py", tmp_path / "my_envs.py")
    script = tmp_path / "vsop_softplus.py"
    shutil.copy(ROOT / "vsop_continuous.py", script)
    first = uv_run(tmp_path, script.name, "--env-id", "my_envs:Counting-v0", "--total-timesteps", "512", *SHORT)
    assert first.returncode == 0, first.stderr[-3000:]
    assert first.stdout.startswith("vsop_softplus.py: my_envs:Counting-v0 for 512 steps | exp_name vsop_softplus")
    (run_dir,) = (tmp_path / "runs").iterdir()  # ":" is no character of a folder name
    assert run_dir.name.startswith("my_envs_Counting-v0__vsop_softplus__1__") and (run_dir / "checkpoint.pt").is_file()

    # the renamed copy, imported as its folder's Python imports it, resumes its own run and loads its policy;
    # in this process, as `uv run` above already showed that the file starts on its own
    monkeypatch.syspath_prepend(str(tmp_path))  # my_envs, as the copy's folder is on its own sys.path
    copy = import_copy(script, monkeypatch)
    capsys.readouterr()
    resume = ["--resume", f"runs/{run_dir.name}", "--total-timesteps", "768", "--no-progress"]
    assert run_in_process(copy, resume, tmp_path) == 0
    assert f"resuming runs/{run_dir.name} at global_step=512" in capsys.readouterr().out
    assert copy.load_policy(str(run_dir))(np.zeros(1, np.float32)).shape == (1,)
    # a checkpoint names its algorithm, not its file: another algorithm still refuses it
    ppo = load_script("ppo_continuous")
    with pytest.raises(ppo.UsageError, match="a checkpoint of vsop_continuous, not of ppo_continuous"):
        ppo.load_policy(str(run_dir))

    # one more hidden layer: the saved network no longer fits, and the error names the parameters, not flags
    text = script.read_text()
    assert text.count("for d_in in (in_dim, args.width):") == 1
    script.write_text(
        text.replace("for d_in in (in_dim, args.width):", "for d_in in (in_dim, args.width, args.width):")
    )
    edited = import_copy(script, monkeypatch)
    with pytest.raises(edited.UsageError) as refused:
        run_in_process(edited, [*resume[:2], "--total-timesteps", "1024"], tmp_path)
    (line,) = str(refused.value).splitlines()
    assert line.startswith(f"--resume runs/{run_dir.name}: the saved network does not fit")
    assert 'Missing key(s) in state_dict: "critic.6.u", "critic.6.v", "critic.6.layer.weight"' in line
    assert 'Unexpected key(s) in state_dict: "critic.6.weight", "critic.6.bias"' in line
    assert "total-timesteps" not in line


def import_copy(path, monkeypatch):
    """The script at path imported as the module of its name."""
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, path.stem, module)
    spec.loader.exec_module(module)
    return module
