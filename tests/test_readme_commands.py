"""Every command of README.md, the docs/ pages and benchmark/README.md runs as a reader would type it.

The bash blocks run in bash with an empty PATH, so that no program starts: each command is recorded instead,
after bash has expanded its variables, loops and line continuations. Then each `uv run python SCRIPT ...`
has its flags parsed by that script's own parser (a training script's tyro parser, a benchmark tool's
argparse parser: nothing trains), each `uv run bash SCRIPT ...` runs as a --dry-run, and a bash or python
command without `uv run` fails (outside the block of pip instructions), so that a renamed flag or a missing
`uv run` fails here instead of for a newcomer. Inline commands of the prose that start with `uv run` count
too. A `...` in a command stands for the rest of a command shown above: those flags are not checked for
completeness, only for being known.
"""

import argparse
import contextlib
import importlib
import io
import os
import re
import shlex
import subprocess
from pathlib import Path

import pytest
import tyro

from tests.harness import ROOT, load_script

READMES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "benchmark" / "README.md"]
# appends a command's argv to $RECORD, NUL-separated, a "\n" field after it (read_record reads them back)
RECORD_ARGV = r"""printf '%s\0' "$@" >> "$RECORD"; printf '\n\0' >> "$RECORD";"""
RECORDER = f"\ncommand_not_found_handle() {{ {RECORD_ARGV} return 0; }}\n"
# stands for the interpreter a grid preset starts: records its working folder, then its argv
PYTHON_RECORDER = f'#!/bin/bash\nset -- "$PWD" "$@"\n{RECORD_ARGV}\n'
UV_OPTIONS_WITH_VALUE = {"--extra", "--with", "--group", "--python", "--package"}


def bash_blocks(text: str) -> list[str]:
    return re.findall(r"^```(?:bash|sh|shell)\n(.*?)^```", text, flags=re.S | re.M)


def recorded_commands(block: str, folder: Path) -> list[list[str]]:
    """The commands a bash block runs, each as its argv after bash's expansions, none of them started."""
    record = folder / "record"
    record.write_bytes(b"")
    empty = folder / "empty"
    empty.mkdir(exist_ok=True)
    result = subprocess.run(
        ["/bin/bash", "-c", RECORDER + block],
        cwd=folder,
        env={"PATH": str(empty), "RECORD": str(record), "HOME": str(folder)},
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert result.returncode == 0, result.stderr
    return read_record(record)


def read_record(record: Path) -> list[list[str]]:
    """The argvs that RECORD_ARGV appended to the file record, in order."""
    commands, current = [], []
    for field in record.read_bytes().split(b"\0")[:-1]:
        if field == b"\n":
            commands.append(current)
            current = []
        else:
            current.append(field.decode())
    return commands


def inline_commands(text: str) -> list[list[str]]:
    """`uv run ...` spans of the prose (outside code blocks), as argv."""
    prose = re.sub(r"^```.*?^```", "", text, flags=re.S | re.M)
    spans = (" ".join(m.group(1).split()) for m in re.finditer(r"`([^`]+)`", prose))
    return [shlex.split(span) for span in spans if span.startswith("uv run ")]


def commands_of(readme: Path, folder: Path) -> list[tuple[str, list[str], bool]]:
    """(where, argv, in a block of pip instructions) of every command of a README."""
    text = readme.read_text()
    out = []
    for i, block in enumerate(bash_blocks(text)):
        argvs = recorded_commands(block, folder)
        pip_block = any(argv[0] == "pip" for argv in argvs)
        out += [(f"{readme.name} block {i + 1}", argv, pip_block) for argv in argvs]
    out += [(f"{readme.name} prose", argv, False) for argv in inline_commands(text)]
    return out


def after_uv_run(argv: list[str]) -> list[str]:
    """The command that `uv run [options]` runs."""
    assert argv[:2] == ["uv", "run"], argv
    rest, i = argv[2:], 0
    while i < len(rest) and rest[i].startswith("-"):
        i += 2 if rest[i] in UV_OPTIONS_WITH_VALUE else 1
    return rest[i:]


class Parsed(BaseException):  # not an Exception: a tool that turns errors into one line lets it through
    """Raised once a benchmark tool's parser has accepted its arguments, before the tool does anything."""


@contextlib.contextmanager
def stop_after_parsing():
    original = argparse.ArgumentParser.parse_known_args
    depth = 0

    def parse_known_args(self, *args, **kwargs):
        nonlocal depth
        depth += 1
        try:
            result = original(self, *args, **kwargs)
        finally:
            depth -= 1
        if depth == 0:
            raise Parsed
        return result

    argparse.ArgumentParser.parse_known_args = parse_known_args
    try:
        yield
    finally:
        argparse.ArgumentParser.parse_known_args = original


def check_python(where: str, script: str, flags: list[str]) -> None:
    elided = "..." in flags
    flags = [f for f in flags if f != "..."]
    err = io.StringIO()
    path = ROOT / script
    assert path.is_file(), f"{where}: {script} does not exist"
    try:
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(err):
            if path.parent == ROOT:  # a training script
                module = load_script(path.stem)
                args = tyro.cli(module.Args, args=flags)
                if args.config is not None and args.config.startswith("configs/"):  # its keys, checked by tyro
                    tyro.cli(module.Args, args=[*module.config_flags(str(ROOT / args.config), True), *flags])
            else:
                module = importlib.import_module(".".join(path.relative_to(ROOT).with_suffix("").parts))
                with stop_after_parsing():
                    code = module.main(flags)  # returns only on an error: the tools report it as one line
                raise SystemExit(code if code else f"{script} never parsed its arguments")
    except Parsed:
        pass
    except SystemExit as e:
        message = err.getvalue().strip() or str(e.code)
        if e.code and not (elided and "are required" in message):
            pytest.fail(f"{where}: {shlex.join([script, *flags])}: {message}")


def check_bash(where: str, script: str, flags: list[str], folder: Path) -> None:
    """A grid preset, run as a --dry-run: it prints the grid and starts nothing. The preset's bash runs as
    typed; each benchmark/run.py it calls (Classic Control's calls it 80 times) runs in this process instead of
    an interpreter of its own, which PYTHON points at a recorder of its calls."""
    flags = [f for f in flags if f != "..."]
    if "--dry-run" not in flags:
        separator = flags.index("--") if "--" in flags else len(flags)
        flags = [*flags[:separator], "--dry-run", *flags[separator:]]
    record, recorder = folder / "run_py_calls", folder / "python"
    record.write_bytes(b"")
    recorder.write_text(PYTHON_RECORDER)
    recorder.chmod(0o755)
    env = dict(os.environ, PYTHON=str(recorder), RECORD=str(record))
    command = shlex.join([script, *flags])
    result = subprocess.run(
        ["bash", str(ROOT / script), *flags], cwd=folder, env=env, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 0, f"{where}: {command}: {result.stderr[-2000:]}"
    calls = read_record(record)
    assert calls, f"{where}: {command} never called benchmark/run.py"
    run = importlib.import_module("benchmark.run")
    for cwd, tool, *argv in calls:
        assert tool == "benchmark/run.py", f"{where}: {command} runs {tool}"
        out, err = io.StringIO(), io.StringIO()
        with contextlib.chdir(cwd), contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            try:
                code = run.main(argv)
            except SystemExit as e:  # argparse's exit 2 on a flag it does not know
                code = e.code
        assert code == 0, f"{where}: {command}: {shlex.join(argv)}: {err.getvalue()[-2000:]}"
        assert "runs in the grid" in out.getvalue()


def test_the_recorder_sees_expanded_commands_and_starts_nothing(tmp_path):
    block = 'C="a b"\nfor s in x y; do\n    uv run python ${s}.py --n $C \\\n        --m 1\ndone\nrm -rf "$HOME"\n'
    assert recorded_commands(block, tmp_path) == [
        ["uv", "run", "python", "x.py", "--n", "a", "b", "--m", "1"],
        ["uv", "run", "python", "y.py", "--n", "a", "b", "--m", "1"],
        ["rm", "-rf", str(tmp_path)],
    ]
    assert tmp_path.is_dir()


def test_a_renamed_flag_or_a_missing_uv_run_fails(tmp_path):
    with pytest.raises(pytest.fail.Exception, match="--steps"):
        check_python("here", "vsop_continuous.py", ["--env-id", "Hopper-v4", "--steps", "5"])
    with pytest.raises(pytest.fail.Exception, match="--env-ids.* is required|required.*--env-ids"):
        check_python("here", "benchmark/run.py", ["--scripts", "vsop_continuous.py", "--envs", "Hopper-v4"])
    with pytest.raises(AssertionError, match="unrecognized arguments: --workerz 2"):  # run.py's, in a preset
        check_bash("here", "benchmark/classic.sh", ["--workerz", "2"], tmp_path)
    with pytest.raises(AssertionError, match="missing `uv run`"):
        check_command("here", ["bash", "benchmark/procgen.sh", "--dry-run"], False, tmp_path)


def check_command(where: str, argv: list[str], pip_block: bool, folder: Path) -> None:
    if argv[0] in ("bash", "python", "pytest") and not pip_block:
        raise AssertionError(f"{where}: {shlex.join(argv)}: missing `uv run` (the project's environment)")
    if argv[0] != "uv":
        return  # pip's own instructions, and commands of other programs
    command = after_uv_run(argv)
    if command[0] == "python":
        check_python(where, command[1], command[2:])
    elif command[0] == "bash":
        check_bash(where, command[1], command[2:], folder)


@pytest.mark.parametrize("readme", READMES, ids=lambda p: str(p.relative_to(ROOT)))
@pytest.mark.slow
def test_every_command_of_the_readme_parses(tmp_path, readme):
    commands = commands_of(readme, tmp_path)
    checked = [argv for _, argv, _ in commands if argv[0] == "uv" and after_uv_run(argv)[0] in ("python", "bash")]
    assert checked  # the page's commands were found
    for where, argv, pip_block in commands:
        check_command(where, argv, pip_block, tmp_path)
