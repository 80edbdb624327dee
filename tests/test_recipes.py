"""The recorded recipes and studies (scripts/train_*.sh, study_kitti_scale_berhu.sh, study_real_drive_photo.sh,
study_stereo_targets.sh):
every main.py command in them is one main.py accepts."""
from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

import options

SCRIPTS_DIR = Path(__file__).resolve().parents[1] / "scripts"
# study_training_aids.sh builds its commands from a bash array: not parsed here
SCRIPTS = sorted([*SCRIPTS_DIR.glob("train_*.sh"), SCRIPTS_DIR / "study_kitti_scale_berhu.sh",
                  SCRIPTS_DIR / "study_real_drive_photo.sh", SCRIPTS_DIR / "study_stereo_targets.sh"])


def main_commands(text: str) -> list[list[str]]:
    """The argument lists of the ``"$PY" main.py ...`` lines of a shell script, continuation lines joined,
    shell variables replaced by their ``NAME=${NAME:-default}`` default, a ``for NAME in A B; do`` loop's
    variable by each of its values (one command each), or else by ``0`` (a path), output redirections dropped. A command that passes its function's arguments on (``"$@"``,
    the ``run NAME OPTIONS...`` helper of the studies) is returned once per ``run`` line, with that line's
    options in place of ``"$@"``."""
    joined = re.sub(r"\\\n\s*", " ", text)
    defaults = dict(re.findall(r"^(\w+)=\$\{\w+:-([^}]*)\}", joined, flags=re.M))
    loops = {name: values.split() for name, values in re.findall(r"^\s*for (\w+) in ([^;]+); do", joined, flags=re.M)}

    def words(line: str, values: dict[str, str] | None = None) -> list[str]:
        known = {**defaults, **(values or {})}
        return shlex.split(re.sub(r"\$\{?(\w+)\}?", lambda m: known.get(m.group(1), "0"), line))

    def each_loop_value(line: str) -> list[dict[str, str]]:
        """One {loop variable: value} per value of the (single) ``for`` loop variable the line uses."""
        used = [name for name in loops if re.search(rf"\$\{{?{name}\b", line)]
        return [{used[0]: value} for value in loops[used[0]]] if used else [{}]

    lines = [line.strip() for line in joined.splitlines()]
    run_lines = [words(line)[2:] for line in lines if line.startswith("run ")]
    commands = []
    for line in lines:
        if not line.startswith('"$PY" main.py '):
            continue
        for values in each_loop_value(line):
            argv = words(line.replace('"$@"', "PASS_THROUGH"), values)[2:]
            if ">" in argv or ">>" in argv:  # the redirection and everything after it
                argv = argv[:min(argv.index(r) for r in (">", ">>") if r in argv)]
            if "PASS_THROUGH" not in argv:
                commands.append(argv)
                continue
            assert run_lines, 'a main.py command passes "$@" on, but the script has no run line'
            at = argv.index("PASS_THROUGH")
            commands.extend(argv[:at] + options_ + argv[at + 1:] for options_ in run_lines)
    return commands


def test_the_recipes_are_found():
    names = {path.name for path in SCRIPTS}
    assert {"train_synthetic_scaffold.sh", "train_synthetic_selfsup.sh", "train_real_checkpoint.sh",
            "train_kitti_scale_checkpoint.sh", "study_kitti_scale_berhu.sh"} <= names


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda path: path.name)
def test_every_main_command_of_a_recipe_parses(script):
    commands = main_commands(script.read_text())
    assert commands, f"{script.name}: no main.py command found"
    for argv in commands:
        options.parse_args(argv)  # exits (SystemExit) on an option main.py no longer has


def test_the_self_supervised_recipe_is_the_measured_one():
    (argv,) = main_commands((SCRIPTS_DIR / "train_synthetic_selfsup.sh").read_text())
    args = options.parse_args(argv)
    assert (args.train_mode, args.scaffold, args.w_photo, args.lr, args.lr_step, args.epochs) == \
        ("sparse+photo", "ipbasic", 10.0, 2e-4, 2, 12)
    assert (args.photo_ssim, args.drop_input_points, args.drop_input_sampling, args.ema_decay) == \
        (True, 0.5, "uniform", 0.99)
    assert args.final_eval and args.max_train_samples in (None, 0)


def test_the_real_drive_study_runs_sparse_against_sparse_photo_with_and_without_the_masks_and_windows():
    commands = main_commands((SCRIPTS_DIR / "study_real_drive_photo.sh").read_text())
    trainings = [options.parse_args(argv) for argv in commands if "--evaluate" not in argv]
    modes = {(a.train_mode, a.photo_min_reproj, a.photo_automask, a.photo_min_parallax, a.near_window)
             for a in trainings}
    assert modes == {("sparse", False, False, 0, 3), ("sparse+photo", False, False, 0, 3),
                     ("sparse+photo", True, True, 0, 3), ("sparse+photo", True, True, 2, 3),
                     ("sparse+photo", True, True, 2, 6)}
    assert {(a.data_layout, a.scaffold, a.epochs, a.drop_input_points) for a in trainings} == \
        {("kitti_raw", "ipbasic", 5, 0.2)}


def test_the_stereo_study_fine_tunes_with_berhu_and_l1_from_the_shipped_checkpoint():
    commands = main_commands((SCRIPTS_DIR / "study_stereo_targets.sh").read_text())
    runs = [options.parse_args(argv) for argv in commands]
    assert sorted(a.criterion for a in runs) == ["berhu", "l1"]
    assert {str(a.init_from) for a in runs} == {"checkpoints/synthetic_kitti_scale_d_select.pth"}
    assert {(a.train_mode, a.lr, a.epochs, a.ema_decay) for a in runs} == {("dense", 1e-4, 30, 0.99)}
