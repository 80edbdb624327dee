"""``main.py --config FILE``: a TOML recipe sets option defaults, the command line wins, and a bad file is a
one-line error naming the file (rc 2, before any work)."""
from __future__ import annotations

import hashlib
import json

import pytest

import main
import options
from tests.test_main import tiny_root  # noqa: F401  (the session's tiny set)


def _write(tmp_path, text: str):
    path = tmp_path / "recipe.toml"
    path.write_text(text)
    return path


def test_keys_with_dashes_or_underscores_lists_and_switches(tmp_path):
    path = _write(tmp_path, 'train-mode = "sparse+photo"\nw_photo = 10\ncrop = [64, 128]\nphoto-ssim = true\n'
                            'photo-automask = false\namp = "bf16"\ndrives = ["a_*", "b_*"]\n')
    args = options.parse_args(["--config", str(path)])
    assert (args.train_mode, args.w_photo, args.crop, args.photo_ssim, args.photo_automask) == \
        ("sparse+photo", 10.0, [64, 128], True, False)
    assert (args.amp, args.drives) == ("bf16", ["a_*", "b_*"])
    assert args.config == path and args.config_sha256 == hashlib.sha256(path.read_bytes()).hexdigest()


def test_the_command_line_wins_wherever_it_stands(tmp_path):
    path = _write(tmp_path, 'lr = 0.002\nepochs = 3\n')
    assert options.parse_args(["--lr", "1e-4", "--config", str(path)]).lr == 1e-4
    assert options.parse_args(["--config", str(path), "--epochs", "5"]).epochs == 5
    assert options.parse_args(["--config", str(path)]).lr == 0.002


def test_options_of_a_recipe_count_as_given(tmp_path):
    """They win over a resumed or evaluated checkpoint's options, as typed ones do."""
    path = _write(tmp_path, 'lr = 0.002\n')
    assert {"lr", "config", "config_sha256"} <= options.explicit_options(["--config", str(path)])
    assert "lr" not in options.explicit_options([])


@pytest.mark.parametrize("text, message", [
    ('trian-mode = "dense"\n', "key 'trian-mode': not an option of main.py"),
    ('[model]\nlayers = 18\n', "key 'model': a TOML table"),
    ('lr = "fast"\n', "argument --lr: invalid float value: 'fast'"),
    ('layers = 50\n', "argument -l/--layers: invalid choice: 50"),
    ('photo-ssim = "yes"\n', "key 'photo-ssim': --photo-ssim is a switch"),
    ('lr = true\n', "key 'lr': --lr takes a value, not true"),
    ('lr = [1, 2]\n', "key 'lr': --lr takes one value, not a list"),
    ('crop = 64\n', "argument --crop: expected 2 arguments"),
    ('config = "other.toml"\n', "key 'config': not an option"),
    ('lr = \n', "not valid TOML"),
])
def test_a_bad_recipe_is_one_line_naming_the_file(tmp_path, capsys, text, message):
    path = _write(tmp_path, text)
    with pytest.raises(SystemExit) as exit_info:
        main.main(["--config", str(path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert exit_info.value.code == 2 and len(err) == 1, err  # one line, no usage block, no traceback
    assert f"--config {path}: " in err[-1] and message in err[-1], err[-1]


def test_a_missing_recipe_or_two_of_them(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main.main(["--config", str(tmp_path / "none.toml")])
    assert f"--config {tmp_path / 'none.toml'}: no such file" in capsys.readouterr().err
    path = _write(tmp_path, "lr = 0.1\n")
    with pytest.raises(SystemExit):
        main.main(["--config", str(path), f"--config={path}"])
    assert "--config given 2 times" in capsys.readouterr().err


def test_a_run_records_the_merged_options_and_the_recipe(tiny_root, tmp_path, one_thread):
    from tests.test_main import tiny_args
    path = _write(tmp_path, 'train-mode = "dense"\ninput = "d"\ncriterion = "l1"\nlr = 0.003\nepochs = 1\n'
                            'max-train-samples = 2\nmax-val-samples = 1\n')
    results = tmp_path / "results"
    assert main.main(tiny_args(tiny_root, results, "--config", str(path), "-b", "2", "--lr", "1e-3",
                               "--no-tensorboard", "--run-name", "recipe", "--width", "8")) == 0
    recorded = json.loads((results / "recipe" / "args.json").read_text())
    assert (recorded["train_mode"], recorded["input"], recorded["criterion"], recorded["lr"]) == \
        ("dense", "d", "l1", 1e-3)
    assert recorded["config"] == str(path)
    assert recorded["config_sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()


def test_an_abbreviated_config_flag_loads_the_recipe(tmp_path):
    """argparse reads --conf as --config: the recipe must be applied, not only recorded in args.json."""
    path = _write(tmp_path, 'lr = 0.002\n')
    assert options.parse_args(["--conf", str(path)]).lr == 0.002
    assert options.parse_args([f"--con={path}"]).lr == 0.002
    assert "lr" in options.explicit_options(["--confi", str(path)])
