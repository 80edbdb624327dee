"""Every command of the README runs as written: each ``main.py`` / ``scripts/*.py`` command line (in the
``bash`` blocks and in inline code) is parsed by the program's own parser, so a renamed or removed flag
fails here; the cheap ones (``main.py`` on paths a user has, ``make_generic_folder.py``) are run, in
README order, in a scratch folder on a tiny synthetic set (their sizes overridden by options appended
to the README's). CI's ``.ci/run`` must hold the README's test command verbatim.
"""
from __future__ import annotations

import argparse
import hashlib
import importlib
import json
import re
import shlex
import subprocess
from dataclasses import dataclass
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
README = REPO_ROOT / "README.md"
PYTHON, TORCHRUN = ".venv/bin/python", ".venv/bin/torchrun"
COMMAND_START = re.compile(r"^(\.venv/bin/|python|torchrun|pip|bash )")
TINY_RAW = dict(n_drives=2, n_frames=14, height=64, width=224, velodyne_bin=True, workers=1)
# appended to a README training command: a one-step run on the tiny set
TINY_TRAINING = ["-l", "18", "--width", "8", "--epochs", "1", "--max-train-samples", "2", "--max-val-samples", "2",
                 "-b", "2", "-w", "0", "--no-progress", "--no-tensorboard", "--threads", "1", "--cpu",
                 "--vis-samples", "1"]
TINY_EVALUATION = ["--cpu", "-w", "0", "--no-progress", "--max-val-samples", "2", "--threads", "1"]


@dataclass(frozen=True)
class Command:
    line: int  # README line where the command starts
    tokens: tuple[str, ...]  # one simple command (a line chained with && gives several)

    @property
    def text(self) -> str:
        return " ".join(self.tokens)

    def program(self) -> tuple[str, list[str]]:
        """("main.py" | "scripts/NAME.py" | another program, its arguments)."""
        tokens = list(self.tokens)
        if tokens[0] == PYTHON and len(tokens) > 1 and tokens[1].endswith(".py"):
            return tokens[1], tokens[2:]
        if tokens[0] == TORCHRUN and "main.py" in tokens:
            return "main.py", tokens[tokens.index("main.py") + 1:]
        return tokens[0], tokens[1:]


def readme_commands(text: str) -> list[Command]:
    """The shell commands of README ``text``: the lines of its bash blocks (continuations joined,
    comments dropped, ``&&`` chains split) and its inline code spans that start like a command."""
    found = []
    lines = text.splitlines()
    in_block, pending, start = False, "", 0
    for number, line in enumerate(lines, 1):
        if line.startswith("```"):
            in_block = line.strip() == "```bash"
            continue
        if in_block:
            if not pending:
                start = number
            if line.rstrip().endswith("\\"):
                pending += line.rstrip()[:-1] + " "
                continue
            found += _simple_commands(pending + line, start)
            pending = ""
        else:
            for span in re.findall(r"`([^`]+)`", line):
                if COMMAND_START.match(span) and " " in span:
                    found += _simple_commands(span, number)
    return found


def _simple_commands(line: str, number: int) -> list[Command]:
    tokens = shlex.split(line, comments=True)
    commands, current = [], []
    for token in tokens + ["&&"]:
        if token == "&&":
            if current:
                commands.append(Command(number, tuple(current)))
            current = []
        else:
            current.append(token)
    return commands


COMMANDS = readme_commands(README.read_text())


def _id(command: Command) -> str:
    return f"L{command.line}:{command.text[:70]}"


def test_the_readme_has_commands_of_every_kind():
    programs = {command.program()[0] for command in COMMANDS}
    assert {"main.py", "python3.11", ".venv/bin/pip", "bash"} <= programs
    assert any(p.startswith("scripts/") for p in programs)
    assert sum(command.program()[0] == "main.py" for command in COMMANDS) >= 10


@pytest.mark.parametrize("command", COMMANDS, ids=_id)
def test_readme_command_parses(command: Command, capsys):
    program, args = command.program()
    first = command.tokens[0]
    assert first not in ("python", "python3", "torchrun", "pip", "pytest"), (
        f"README line {command.line}: {first!r} is not on a fresh shell's PATH after the quick start; "
        f"write {PYTHON} / {TORCHRUN} / .venv/bin/pip: {command.text}")
    if program == "main.py":
        import options
        _parse(options.parse_args, args, command, capsys)
    elif program.startswith("scripts/"):
        assert (REPO_ROOT / program).is_file(), f"README line {command.line}: no {program}"
        if program.endswith(".sh"):
            raise AssertionError(f"README line {command.line}: run shell scripts with bash, not python")
        module = importlib.import_module(program[:-3].replace("/", "."))
        _parse(lambda argv: _parse_only(module.main, argv), args, command, capsys)
    elif program == "python3.11":
        assert args == ["-m", "venv", ".venv"], command.text
    elif program == ".venv/bin/pip" and args[:2] == ["install", "-r"]:
        assert (REPO_ROOT / args[2]).is_file(), command.text
    elif program == ".venv/bin/pip":  # the CUDA build of the pinned torch, from PyTorch's index
        pinned = re.search(r"^torch==\S+", (REPO_ROOT / "requirements.txt").read_text(), flags=re.M).group(0)
        assert args[:2] == ["install", pinned] and args[2] == "--index-url", command.text
        assert re.fullmatch(r"https://download\.pytorch\.org/whl/cu\d+", args[3]), command.text
    elif program == PYTHON and args[:1] == ["-c"]:  # a one-line check, e.g. of the CUDA build
        compile(args[1], f"README line {command.line}", "exec")
    elif program == PYTHON:
        assert args[:2] == ["-m", "pytest"], command.text
    elif program == "bash":
        script = REPO_ROOT / args[0]
        assert script.is_file(), f"README line {command.line}: no {args[0]}"
        assert subprocess.run(["bash", "-n", str(script)]).returncode == 0, f"{args[0]}: bash syntax error"
    elif program == ".venv/bin/tensorboard":
        assert args[0] == "--logdir", command.text
    else:
        raise AssertionError(f"README line {command.line}: this test does not know how to check {program!r}")


class _Parsed(Exception):
    """Raised once a script's argument parser has accepted the arguments: the script goes no further."""


def _parse_only(script_main, argv: list[str]) -> None:
    """Run ``script_main(argv)`` up to its argument parsing: its own parser (however it is built) checks
    ``argv``, then ``_Parsed`` stops the script before it does any work."""
    original = argparse.ArgumentParser.parse_args

    def parse_then_stop(self, args=None, namespace=None):
        original(self, args, namespace)
        raise _Parsed

    argparse.ArgumentParser.parse_args = parse_then_stop
    try:
        script_main(argv)
    except _Parsed:
        return
    finally:
        argparse.ArgumentParser.parse_args = original
    raise AssertionError(f"{script_main.__module__}.main returned without parsing its arguments")


def _parse(parse_args, args: list[str], command: Command, capsys) -> None:
    try:
        parse_args(args)
    except SystemExit as exit_info:
        message = capsys.readouterr().err.strip().splitlines()[-1:] or [""]
        assert exit_info.code == 0, f"README line {command.line}: {command.text}\n{message[0]}"


def test_ci_runs_the_readme_test_command_verbatim():
    quick_start = next(c for c in COMMANDS if c.program() == (PYTHON, ["-m", "pytest", "-q"]))
    line = README.read_text().splitlines()[quick_start.line - 1]
    assert (REPO_ROOT / ".ci" / "run").read_text().rstrip().splitlines()[-1] == line


# ============================================================================ running the cheap ones

@pytest.fixture(scope="module")
def tiny_set(tmp_path_factory) -> Path:
    from synthetic import SyntheticConfig, ensure_synthetic_dataset
    return ensure_synthetic_dataset(tmp_path_factory.getbasetemp() / "s2d_raw_cache", SyntheticConfig(**TINY_RAW))


INPUT_OPTIONS = ("--data-folder", "--raw-folder", "--evaluate", "--predict", "--resume", "--init-from", "--rgb",
                 "--sparse", "--intrinsics")


def _cheap(command: Command) -> bool:
    """main.py jobs and the rig-folder script on paths a user has: relative ones (no ../shared, no /data)
    whose inputs exist once the README's earlier commands ran (the rig folder, the quick start's run);
    torchrun, the generators, the studies and commands on placeholders are only parsed."""
    program, args = command.program()
    if command.tokens[0] != PYTHON or program not in ("main.py", "scripts/make_generic_folder.py"):
        return False
    if "--help" in args or any(a.startswith(("/", "..")) for a in args):
        return False
    inputs = [args[i + 1] for i, a in enumerate(args[:-1]) if a in INPUT_OPTIONS and not args[i + 1].startswith("-")]
    return all(Path(path).exists() for path in inputs)


def _with_repo_configs(args: list[str]) -> list[str]:
    """``--config configs/X.toml`` made absolute: the cheap commands run in a scratch folder."""
    return [str(REPO_ROOT / a) if i and args[i - 1] == "--config" else a for i, a in enumerate(args)]


def test_cheap_readme_commands_run_on_tiny_data(tiny_set, tmp_path, monkeypatch, one_thread):
    import main
    from scripts import make_generic_folder
    monkeypatch.chdir(tmp_path)
    ran = []
    for command in filter(_cheap, COMMANDS):
        program, args = command.program()
        args = _with_repo_configs(args)
        if program == "scripts/make_generic_folder.py":
            code = make_generic_folder.main(args + ["--synthetic-root", str(tiny_set)])
        elif "--evaluate" in args or "--predict" in args:
            tiny = ["--cpu"] if "--predict" in args else TINY_EVALUATION
            if "--test" in args:  # a submission holds every test frame: no --max-val-samples
                tiny = [token for token in tiny if token not in ("--max-val-samples", "2")]
            code = main.main(args + tiny)
        else:
            data = [] if "--data-folder" in args else ["--data-folder", str(tiny_set)]
            code = main.main(args + data + TINY_TRAINING)
        assert code == 0, f"README line {command.line}: {command.text}"
        ran.append(command.text)
    quick_start = tmp_path / "results" / "quickstart"
    assert (quick_start / "last.pth").is_file() and (quick_start / "eval_last_select.json").is_file()  # --final-eval
    recorded = json.loads((quick_start / "args.json").read_text())
    assert recorded["config"] == str(REPO_ROOT / "configs" / "quickstart.toml") and len(recorded["config_sha256"]) == 64
    assert list((tmp_path / "preds").glob("*.png")) and list((tmp_path / "submission").glob("*.png"))
    assert list((tmp_path / "out").glob("*.ply")) and list((tmp_path / "out").glob("*_valid.png"))
    assert list((tmp_path / "out_fill").glob("*_depth.png")) and not list((tmp_path / "out_fill").glob("*.ply"))
    assert any("--data-layout folder" in text for text in ran) and len(ran) >= 8


# ============================================================================ what the README says

def test_the_readme_is_a_short_manual():
    assert len(README.read_text().splitlines()) <= 300, "studies and measurements belong in docs/ (docs/README.md)"


def test_the_quick_start_is_two_short_commands():
    lines = README.read_text().split("## Quick start", 1)[1].split("```bash\n", 1)[1].split("```", 1)[0].splitlines()
    assert len(lines) == 2 and lines[0].endswith(".venv/bin/python main.py --config configs/quickstart.toml")
    assert len(lines[0]) <= 160


def test_the_shipped_checkpoints_hashes_are_the_files():
    text = README.read_text()
    for path in sorted((REPO_ROOT / "checkpoints").glob("*.pth")):
        digest = hashlib.sha256(path.read_bytes()).hexdigest()
        assert f"`{path.name}` `{digest}`" in text, f"README: the SHA-256 of {path.name} is {digest}"
