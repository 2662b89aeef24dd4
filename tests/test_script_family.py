"""The training scripts of one family share their code: a name defined in two or more of them is the same code.

Each script is parsed with ast; every top-level function, class and assignment is compared, by name, with
the same name in the other scripts of its family, the script's own name aside (e.g. `ppo_continuous` in a
usage line). A name may differ only if ALGORITHM_SPECIFIC says why. The rule is derived from the files, so a
new script of a family is covered without editing this test. A name that all but a few scripts share may
differ in those few if SCRIPT_SPECIFIC names them and says why; the others still have to agree, and a
version that ADDS_LINES_ONLY names may only add lines to the one they share.

Across families: an algorithm's continuous and discrete scripts (vsop_continuous.py, vsop_discrete.py) are
the same code but for the action space, so every name they both define is the same, the ones
ACTION_SPACE_SPECIFIC names aside; and the discrete family's categorical log-probability is the ProcGen
family's.
"""

import ast
import dataclasses
import difflib
from pathlib import Path

import pytest

from tests.harness import ROOT, load_script, preset

FAMILIES = {family: sorted(ROOT.glob(f"*_{family}.py")) for family in ("continuous", "discrete", "procgen", "envpool")}

# names whose code is the algorithm, and so may differ between the scripts that define them
ALGORITHM_SPECIFIC = {
    "Args": "the algorithm's hyperparameters and their defaults",
    "validate_algorithm_args": "checks of the algorithm's own hyperparameters",
    "mlp": "a plain network, or one with spectral normalisation and consistent dropout",
    "make_optimizer": "Adam, or AdamW with the weight decay of the dropout prior",
    "rollout_and_advantages": "acting with the mean network, or with Thompson sampling",
    "minibatch_loss": "the loss of the algorithm",
    "update": "the update of the algorithm (PPO: clip fractions and --target-kl)",
    "advantage_histograms": "what the policy gradient sees of the advantages",
}
# names algorithm-specific in one family only, on top of ALGORITHM_SPECIFIC
FAMILY_SPECIFIC = {
    "continuous": {},
    "discrete": {},
    "procgen": {"torso": "the IMPALA CNN, or with consistent dropout and a spectrally normalised dense layer"},
    "envpool": {},
}
# names that the scripts share except the ones named here, and why those differ
SCRIPT_SPECIFIC = {
    "Agent": {"rmpg_continuous.py": "a critic Q(s, a) of observation and action, and V(s) as its mean over pi"},
    "main": {
        "a3c_continuous.py": "hands the training to the asynchronous workers under --num-workers N > 1",
        "a3c_discrete.py": "hands the training to the asynchronous workers under --num-workers N > 1",
        **{
            f"vsop_{family}.py": "relu(A)'s diagnostic (few positive advantages) and --value-bias-from-returns"
            for family in ("continuous", "discrete", "envpool", "procgen")
        },
    },
}
# names that differ between an algorithm's continuous and discrete scripts, and why
ACTION_SPACE_SPECIFIC = {
    "Args": "Table 3's defaults (MuJoCo), or Table 7's (Classic Control, CartPole-v1); --clip-action with a box",
    "Agent": "a diagonal Gaussian policy, or a categorical one over the actor's logits",
    "collect_rollout": "the log-probabilities of the sampled actions under the policy head",
    "rollout_and_advantages": "the actor whose dropout masks are drawn at once: actor_mean, or actor",
    "update": "actions as vectors, or as indices",
    "make_env": "ClipAction where there is an action box",
    "make_envs": "the action space the script refuses: all but a Box, or a Box (naming the other script)",
    "env_spaces": "the discrete scripts register MinAtar's ids first (MinAtar is discrete only)",
    "Policy": "the Gaussian mean clipped to the action box, or the most probable action",
}
# (name, script) of SCRIPT_SPECIFIC whose version is the shared one with lines added, and nothing else changed
ADDS_LINES_ONLY = {("main", script) for script in SCRIPT_SPECIFIC["main"]}
BANNER = "# Plumbing:"


def definitions(path: Path) -> dict[str, str]:
    """{name: source} of the module's top-level definitions, in order, with the script's own name replaced."""
    return {name: code.replace(path.stem, "SCRIPT") for name, (_, code) in located_definitions(path).items()}


def located_definitions(path: Path) -> dict[str, tuple[int, str]]:
    """{name: (first line, source)} of the module's top-level definitions, in order."""
    source = path.read_text()
    tree = ast.parse(source)
    lines = source.splitlines(keepends=True)
    out = {}
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            name = node.name
        elif isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
            name = node.targets[0].id
        elif isinstance(node, ast.If) and ast.unparse(node.test) == "__name__ == '__main__'":
            name = "__main__"
        else:
            continue
        start = node.decorator_list[0].lineno if getattr(node, "decorator_list", None) else node.lineno
        out[name] = (start, "".join(lines[start - 1 : node.end_lineno]))
    return out


def plumbing_names(path: Path) -> list[str]:
    """The top-level names defined after the plumbing banner, in order."""
    source = path.read_text()
    assert source.count(BANNER) == 1, f"{path.name}: one '{BANNER}' banner expected"
    banner_line = source[: source.index(BANNER)].count("\n") + 1
    return [name for name, (line, _) in located_definitions(path).items() if line > banner_line]


def differences(scripts: list[Path], specific: dict[str, str] | None = None) -> list[str]:
    """One line per shared name whose code is not the same in every script that defines it, the names of
    ALGORITHM_SPECIFIC and of `specific` (a family's own) aside, and the scripts SCRIPT_SPECIFIC names for a
    name, which are held to ADDS_LINES_ONLY."""
    defs = {path.name: definitions(path) for path in scripts}
    names = sorted({name for d in defs.values() for name in d})
    report = []
    for name in names:
        own = {script for script in SCRIPT_SPECIFIC.get(name, {}) if name in defs.get(script, {})}
        holders = [script for script, d in defs.items() if name in d and script not in own]
        if len(holders) + len(own) < 2 or not holders or name in ALGORITHM_SPECIFIC or name in (specific or {}):
            continue
        variants: dict[str, list[str]] = {}
        for script in holders:
            variants.setdefault(defs[script][name], []).append(script)
        if len(variants) > 1:
            report.append(f"{name} differs: " + " | ".join(", ".join(group) for group in variants.values()))
            continue
        (shared,) = variants
        for script in sorted(own):
            if (name, script) in ADDS_LINES_ONLY and not only_adds_lines(shared, defs[script][name]):
                report.append(f"{name} of {script} changes lines of the shared {name}, not only adds some")
    return report


def only_adds_lines(shared: str, version: str) -> bool:
    """Whether version is shared with lines inserted and none changed or removed."""
    matcher = difflib.SequenceMatcher(None, shared.splitlines(), version.splitlines(), autojunk=False)
    return all(tag in ("equal", "insert") for tag, *_ in matcher.get_opcodes())


@pytest.mark.parametrize("family", [f for f, scripts in FAMILIES.items() if len(scripts) >= 2])
def test_shared_names_are_identical(family):
    problems = differences(FAMILIES[family], FAMILY_SPECIFIC[family])
    assert not problems, "\n".join(problems)


@pytest.mark.parametrize("family", [f for f, scripts in FAMILIES.items() if scripts])
def test_layout_args_algorithm_main_then_plumbing(family):
    for path in FAMILIES[family]:
        names = list(definitions(path))
        assert names[:3] == ["SCRIPT", "ALGORITHM", "Args"], f"{path.name} starts with {names[:3]}"
        plumbing = plumbing_names(path)
        before = names[: names.index(plumbing[0])]
        assert before[-1] == "main", f"{path.name}: main() should close the algorithm part, not {before[-1]}"
        specific = [name for name in plumbing if name in ALGORITHM_SPECIFIC or name in FAMILY_SPECIFIC[family]]
        assert not specific, f"{path.name}: algorithm-specific {specific} under the plumbing banner"
    # every script of a family has the same plumbing, in the same order
    orders = {path.name: plumbing_names(path) for path in FAMILIES[family]}
    assert len({tuple(order) for order in orders.values()}) == 1, orders


def test_script_specific_names_are_defined_and_differ_where_they_say():
    """Every exception names a script that defines the name, and is needed: that version differs."""
    scripts = {path.name: definitions(path) for paths in FAMILIES.values() for path in paths}
    for name, own in SCRIPT_SPECIFIC.items():
        assert name not in ALGORITHM_SPECIFIC, name
        for script, reason in own.items():
            assert name in scripts[script] and reason, (name, script)
            others = {d[name] for other, d in scripts.items() if other not in own and name in d}
            assert scripts[script][name] not in others, f"{name} of {script} is the shared one: drop the exception"
    assert ADDS_LINES_ONLY <= {(name, script) for name, own in SCRIPT_SPECIFIC.items() for script in own}


def test_an_exception_that_may_only_add_lines_is_held_to_it(tmp_path):
    """main of a3c_continuous.py may add lines to the shared main; changing one of the shared lines is reported."""
    template, a3c = ROOT / "ppo_continuous.py", ROOT / "a3c_continuous.py"
    assert differences([template, a3c]) == []
    changed = tmp_path / "a3c_continuous.py"
    changed.write_text(
        a3c.read_text().replace(
            "    writer = run.start(agent, optimizer, envs, compiled=gradient_fn is not loss_and_gradient)",
            "    writer = run.start(agent, optimizer, envs, compiled=gradient_fn is not loss_and_gradient)  # !",
            1,
        )
    )
    assert differences([template, changed]) == [
        "main of a3c_continuous.py changes lines of the shared main, not only adds some"
    ]


def test_the_comparison_finds_a_changed_line(tmp_path):
    """The rule itself: one changed line in a shared function is reported with the scripts on each side."""
    template = ROOT / "vsop_continuous.py"
    copy = tmp_path / "copy_continuous.py"
    copy.write_text(
        template.read_text().replace("vsop_continuous", "copy_continuous").replace("stamp += 1", "stamp += 2")
    )
    renamed = tmp_path / "renamed_continuous.py"
    renamed.write_text(template.read_text().replace("vsop_continuous", "renamed_continuous"))
    assert differences([template, renamed]) == []  # the script's own name aside
    assert differences([template, renamed, copy]) == [
        "Run differs: vsop_continuous.py, renamed_continuous.py | copy_continuous.py"
    ]


@pytest.mark.parametrize("path", FAMILIES["continuous"], ids=lambda p: p.stem)
def test_each_script_s_config_holds_its_defaults(path):
    """configs/mujoco/{algo}.toml and the script's defaults are both the paper's column: they must agree."""
    script = load_script(path.stem)
    config = ROOT / "configs" / "mujoco" / f"{path.stem.removesuffix('_continuous')}.toml"
    values = preset(script, config)
    defaults = script.Args()
    assert {key: getattr(defaults, key) for key in values} == values
    script.validate_args(dataclasses.replace(defaults, **values))


def twins() -> list[tuple[Path, Path]]:
    """(continuous script, discrete script) of every algorithm that has both."""
    discrete = {path.stem.removesuffix("_discrete"): path for path in FAMILIES["discrete"]}
    return [
        (path, discrete[algo])
        for path in FAMILIES["continuous"]
        if (algo := path.stem.removesuffix("_continuous")) in discrete
    ]


def twin_differences(continuous: Path, discrete: Path, exempt: dict[str, str] = ACTION_SPACE_SPECIFIC) -> list[str]:
    """The names both scripts define whose code differs, those of exempt aside."""
    a, b = definitions(continuous), definitions(discrete)
    return [
        f"{name} differs: {continuous.name} | {discrete.name}"
        for name in a
        if name in b and name not in exempt and a[name] != b[name]
    ]


@pytest.mark.parametrize("pair", twins(), ids=lambda pair: pair[1].stem)
def test_continuous_and_discrete_scripts_differ_only_in_the_action_space(pair):
    problems = twin_differences(*pair)
    assert not problems, "\n".join(problems)


def test_action_space_exceptions_are_needed():
    """Every name of ACTION_SPACE_SPECIFIC differs in some pair of twins (else drop it); vsop and ppo have both."""
    assert {discrete.name for _, discrete in twins()} >= {"vsop_discrete.py", "ppo_discrete.py"}
    differing = {line.split()[0] for pair in twins() for line in twin_differences(*pair, exempt={})}
    assert set(ACTION_SPACE_SPECIFIC) <= differing, set(ACTION_SPACE_SPECIFIC) - differing


def test_twin_comparison_finds_a_changed_line(tmp_path):
    """A changed line in a name the twins share is reported; one in an ACTION_SPACE_SPECIFIC name is not."""
    continuous, discrete = ROOT / "vsop_continuous.py", ROOT / "vsop_discrete.py"
    changed = tmp_path / "vsop_discrete.py"
    text = discrete.read_text().replace("stamp += 1", "stamp += 2")
    changed.write_text(text.replace("logits = self.actor(obs)", "logits = self.actor(obs) * 1"))
    assert twin_differences(continuous, changed) == ["Run differs: vsop_continuous.py | vsop_discrete.py"]


def test_the_discrete_family_s_categorical_log_prob_is_the_procgen_family_s():
    versions = {
        definitions(path)["categorical_log_prob_entropy"] for path in FAMILIES["discrete"] + FAMILIES["procgen"]
    }
    assert len(versions) == 1
