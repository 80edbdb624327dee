"""The recorded recipes and studies (scripts/train_*.sh, study_kitti_scale_berhu.sh): every main.py command in
them is one main.py accepts."""
from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

import options

SCRIPTS_DIR = Path(__file__).resolve().parents[1] / "scripts"
# study_training_aids.sh builds its commands from a bash array: not parsed here
SCRIPTS = sorted([*SCRIPTS_DIR.glob("train_*.sh"), SCRIPTS_DIR / "study_kitti_scale_berhu.sh"])


def main_commands(text: str) -> list[list[str]]:
    """The argument lists of the ``"$PY" main.py ...`` lines of a shell script, continuation lines joined,
    shell variables replaced by their ``NAME=${NAME:-default}`` default, or else by a placeholder word."""
    joined = re.sub(r"\\\n\s*", " ", text)
    defaults = dict(re.findall(r"^(\w+)=\$\{\w+:-([^}]*)\}", joined, flags=re.M))
    commands = []
    for line in joined.splitlines():
        line = line.strip()
        if line.startswith('"$PY" main.py '):
            line = re.sub(r"\$\{?(\w+)\}?", lambda m: defaults.get(m.group(1), "X"), line)
            commands.append(shlex.split(line)[2:])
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
