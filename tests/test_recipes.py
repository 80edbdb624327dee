"""The recipes (configs/*.toml, read by ``main.py --config``), the recorded checkpoint trainings
(scripts/train_*.sh) and studies (experiments/study_kitti_scale_berhu.sh, study_real_drive_photo.sh,
study_stereo_targets.sh, study_table3_selfsup.sh): every main.py command in them is one main.py accepts,
and each recipe file gives
exactly the options of the command line it replaced."""
from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

import options

REPO_ROOT = Path(__file__).resolve().parents[1]
SCRIPTS_DIR, EXPERIMENTS_DIR, CONFIGS_DIR = REPO_ROOT / "scripts", REPO_ROOT / "experiments", REPO_ROOT / "configs"
# study_training_aids.sh builds its commands from a bash array: not parsed here
SCRIPTS = sorted([*SCRIPTS_DIR.glob("train_*.sh"), EXPERIMENTS_DIR / "study_kitti_scale_berhu.sh",
                  EXPERIMENTS_DIR / "study_real_drive_photo.sh", EXPERIMENTS_DIR / "study_stereo_targets.sh",
                  EXPERIMENTS_DIR / "study_table3_selfsup.sh"])
CONFIGS = sorted(CONFIGS_DIR.glob("*.toml"))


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
    assert {"train_real_checkpoint.sh", "train_kitti_scale_checkpoint.sh", "study_kitti_scale_berhu.sh"} <= names
    assert {"quickstart.toml", "table3_photo.toml", "table3_sparse_photo.toml", "table3_dense.toml",
            "synthetic_selfsup.toml", "synthetic_scaffold.toml", "real_drive_selfsup.toml", "real_checkpoint.toml",
            "kitti_scale_checkpoint.toml"} <= {path.name for path in CONFIGS}


def _from_config(name: str, *extra: str) -> dict:
    args = vars(options.parse_args(["--config", str(CONFIGS_DIR / name), *extra]))
    assert args.pop("config") == CONFIGS_DIR / name and len(args.pop("config_sha256")) == 64
    return args


def _from_flags(command: str) -> dict:
    args = vars(options.parse_args(shlex.split(command)))
    assert args.pop("config") is None and args.pop("config_sha256") is None
    return args


# The command lines the recipe files replaced (the README's quick start and the removed train_*.sh scripts,
# speed and output-folder options left out): the files must train exactly the same runs.
REPLACED = {
    "quickstart.toml": "--train-mode sparse+photo --input rgbd --layers 18 --width 16 --lr 5e-4 --lr-step 4 "
                       "--epochs 8 --max-train-samples 200 --max-val-samples 40 --scaffold ipbasic --w-photo 10 "
                       "--run-name quickstart --final-eval",
    "synthetic_selfsup.toml": "--train-mode sparse+photo --input rgbd --layers 18 --width 16 --lr 2e-4 --lr-step 2 "
                              "--epochs 12 --max-val-samples 40 --scaffold ipbasic --w-photo 10 --photo-ssim "
                              "--drop-input-points 0.5 --drop-input-sampling uniform --ema-decay 0.99 "
                              "--run-name synthetic_selfsup --final-eval",
    "synthetic_scaffold.toml": "--train-mode dense --input rgbd --layers 18 --width 16 --lr 2e-3 --lr-step 4 "
                               "--epochs 12 --max-val-samples 40 --scaffold ipbasic --criterion l1 "
                               "--run-name synthetic_scaffold --final-eval",
    "kitti_scale_checkpoint.toml": "--val full -m dense -i d -l 18 --width 16 --scaffold ipbasic --scaffold-head "
                                   "select --criterion l1 --crop 256 1216 --lr 2e-3 --lr-step 3 -b 4 --epochs 10 "
                                   "--max-val-samples 16 --run-name kitti_scale_d_select --vis-samples 1",
    "real_checkpoint.toml": "--val full -m dense -i rgbd -l 18 --width 16 --scaffold ipbasic --criterion l1 "
                            "--crop 256 1216 --lr 2e-3 --lr-step 8 -b 4 --epochs 8 --run-name real_rgbd_ipbasic "
                            "--vis-samples 1",
    "real_drive_selfsup.toml": "--data-layout kitti_raw -i rgbd -l 18 --width 16 --scaffold ipbasic --lr 5e-4 "
                               "--lr-step 8 -b 4 --epochs 5 -c berhu --drop-input-points 0.2 --ema-decay 0.99 "
                               "-m sparse+photo --w-photo 10 --photo-ssim --photo-min-reproj --photo-automask "
                               "--photo-min-parallax 2 --near-window 6 --run-name real_drive_selfsup",
}


@pytest.mark.parametrize("name", sorted(REPLACED))
def test_a_recipe_file_gives_the_options_of_the_command_line_it_replaced(name):
    assert _from_config(name) == _from_flags(REPLACED[name])


@pytest.mark.parametrize("path", CONFIGS, ids=lambda path: path.name)
def test_every_recipe_parses_and_says_what_it_is(path):
    _from_config(path.name)
    comments = [line for line in path.read_text().splitlines() if line.startswith("#")]
    assert len(comments) >= 3 and f"--config configs/{path.name}" in "\n".join(comments), \
        f"{path.name}: say in comments what it reproduces and the command that runs it"


@pytest.mark.parametrize("row, paper_rmse", [("photo", "1901.16"), ("sparse_photo", "1384.85"), ("dense", "878.56")])
def test_the_table3_recipes_are_the_papers_setting_and_name_its_number(row, paper_rmse):
    path = CONFIGS_DIR / f"table3_{row}.toml"
    assert f"RMSE {paper_rmse} mm" in path.read_text()
    args = _from_config(path.name)
    mode = {"photo": "photo", "sparse_photo": "sparse+photo", "dense": "dense"}[row]
    assert (args["train_mode"], args["input"], args["layers"], args["width"], args["lr"], args["epochs"]) == \
        (mode, "rgbd", 34, 64, 1e-5, 12)
    assert (args["lr_step"], args["lr_gamma"], args["batch_size"], args["scaffold"], args["val"]) == \
        (5, 0.5, 8, "none", "select")
    if "photo" in mode:
        assert (args["w_photo"], args["w_smooth"]) == (0.1, 0.1)


def test_the_command_line_wins_over_the_recipe():
    args = _from_config("quickstart.toml", "--lr", "1e-3", "--epochs", "2", "--layers", "34")
    assert (args["lr"], args["epochs"], args["layers"], args["width"]) == (1e-3, 2, 34, 16)
    before = _from_config("quickstart.toml")
    assert _from_config("quickstart.toml", "--lr", "1e-3") == {**before, "lr": 1e-3}


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda path: path.name)
def test_every_main_command_of_a_recipe_parses(script):
    commands = main_commands(script.read_text())
    assert commands, f"{script.name}: no main.py command found"
    for argv in commands:
        options.parse_args(argv)  # exits (SystemExit) on an option main.py no longer has


def test_the_self_supervised_recipe_is_the_measured_one():
    args = options.parse_args(["--config", str(CONFIGS_DIR / "synthetic_selfsup.toml")])
    assert (args.train_mode, args.scaffold, args.w_photo, args.lr, args.lr_step, args.epochs) == \
        ("sparse+photo", "ipbasic", 10.0, 2e-4, 2, 12)
    assert (args.photo_ssim, args.drop_input_points, args.drop_input_sampling, args.ema_decay) == \
        (True, 0.5, "uniform", 0.99)
    assert args.final_eval and args.max_train_samples in (None, 0)


def test_the_real_drive_study_runs_sparse_against_sparse_photo_with_and_without_the_masks_and_windows():
    commands = main_commands((EXPERIMENTS_DIR / "study_real_drive_photo.sh").read_text())
    trainings = [options.parse_args(argv) for argv in commands if "--evaluate" not in argv]
    modes = {(a.train_mode, a.photo_min_reproj, a.photo_automask, a.photo_min_parallax, a.near_window)
             for a in trainings}
    assert modes == {("sparse", False, False, 0, 3), ("sparse+photo", False, False, 0, 3),
                     ("sparse+photo", True, True, 0, 3), ("sparse+photo", True, True, 2, 3),
                     ("sparse+photo", True, True, 2, 6)}
    assert {(a.data_layout, a.scaffold, a.epochs, a.drop_input_points) for a in trainings} == \
        {("kitti_raw", "ipbasic", 5, 0.2)}


def test_the_stereo_study_fine_tunes_with_berhu_and_l1_from_the_shipped_checkpoint():
    commands = main_commands((EXPERIMENTS_DIR / "study_stereo_targets.sh").read_text())
    runs = [options.parse_args(argv) for argv in commands]
    assert sorted(a.criterion for a in runs) == ["berhu", "l1"]
    assert {str(a.init_from) for a in runs} == {"checkpoints/synthetic_kitti_scale_d_select.pth"}
    assert {(a.train_mode, a.lr, a.epochs, a.ema_decay) for a in runs} == {("dense", 1e-4, 30, 0.99)}


def test_the_table3_self_supervised_study_changes_one_thing_of_the_cpu_recipe_per_run():
    commands = main_commands((EXPERIMENTS_DIR / "study_table3_selfsup.sh").read_text())
    trainings = [options.parse_args(argv) for argv in commands if "--config" in argv]
    recipe = options.parse_args(["--config", str(CONFIGS_DIR / "table3_cpu_sparse_photo.toml")])
    changed = []
    for args in trainings:
        diff = {k for k, v in vars(args).items() if v != getattr(recipe, k)} - \
            {"config", "config_sha256", "seed", "threads", "workers", "no_progress", "pose_cache", "result_dir", "run_name"}
        changed.append(sorted(diff))
    assert changed == [["train_mode"], ["w_photo"], ["lr"], ["drop_input_points"]]


@pytest.mark.parametrize("path", sorted(CONFIGS_DIR.glob("table3_*.toml")), ids=lambda path: path.name)
def test_every_table3_recipe_trains(path, tmp_path_factory, tmp_path):
    """Each row's recipe, at either scale, trains a step on the tiny set (sizes overridden, the rest as written:
    mode, loss weights, scaffold, criterion, schedule)."""
    import main
    from tests.test_main import tiny_args, tiny_dataset_root
    root = tiny_dataset_root(tmp_path_factory)
    argv = ["--config", str(path), *tiny_args(root, tmp_path, "--width", "8", "--epochs", "1", "-b", "2",
                                              "--max-train-samples", "2", "--max-val-samples", "2", "--crop", "32",
                                              "64", "--no-tensorboard", "--vis-samples", "0", "--run-name", "r")]
    assert main.main(argv) == 0
    saved = options.parse_args(["--config", str(path)])
    trained = (tmp_path / "r" / "train.csv").read_text().splitlines()
    assert len(trained) == 2 and float(trained[1].split(",")[2]) == saved.lr  # one epoch at the recipe's lr
