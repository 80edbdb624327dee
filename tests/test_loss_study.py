"""experiments/loss_study.py without training: command lines, step-time bookkeeping and the table."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO_ROOT / "experiments"))
import loss_study  # noqa: E402
import options  # noqa: E402


def test_every_variant_is_a_valid_sparse_photo_run_with_its_switch(tmp_path):
    args = loss_study.parse_args(["--out", str(tmp_path)])
    parsed = {v: options.parse_args(loss_study.train_argv(tmp_path, tmp_path / "runs", v, args))
              for v in loss_study.VARIANTS}
    paper = parsed["paper"]
    assert paper.train_mode == "sparse+photo" and paper.init_depth == "auto"
    assert (paper.photo_ssim, paper.photo_min_reproj, paper.drop_input_points, paper.w_smooth) == (False, False, 0.0, 0.1)
    assert parsed["ssim"].photo_ssim and parsed["min_reproj"].photo_min_reproj
    assert parsed["automask"].photo_automask and parsed["edge1"].smooth == "edge1"
    assert parsed["outlier"].sparse_outlier_removal
    assert parsed["smooth05"].w_smooth == 0.5 and parsed["drop05"].drop_input_points == 0.5
    for name, value in options.LOSS_PRESETS["ours"].items():
        assert getattr(parsed["ours"], name) == value
    # everything but the loss is identical across the variants
    same = ("lr", "epochs", "batch_size", "width", "seed", "max_train_samples", "max_val_samples", "input")
    for variant, a in parsed.items():
        assert all(getattr(a, key) == getattr(paper, key) for key in same), variant


def test_the_scaffold_study_starts_every_variant_from_the_fill_with_its_photometric_weight(tmp_path):
    args = loss_study.parse_args(["--out", str(tmp_path), "--scaffold", "ipbasic", "--w-photo", "10", "--lr", "5e-4"])
    for variant in loss_study.VARIANTS:
        parsed = options.parse_args(loss_study.train_argv(tmp_path, tmp_path / "runs", variant, args))
        assert (parsed.scaffold, parsed.init_depth, parsed.w_photo, parsed.lr) == ("ipbasic", 0.0, 10.0, 5e-4), variant
    default = options.parse_args(loss_study.train_argv(tmp_path, tmp_path / "runs", "paper", loss_study.parse_args([])))
    assert (default.scaffold, default.w_photo) == ("none", 0.1)


def test_step_times_leave_the_pose_computing_first_epoch_out_of_data_time():
    rows = [{"n_steps": "10", "time_compute": "2.0", "time_data": "5.0"},
            {"n_steps": "30", "time_compute": "1.0", "time_data": "0.1"}]
    times = loss_study.step_times(rows)
    assert times["time_compute_s"] == pytest.approx((10 * 2.0 + 30 * 1.0) / 40)
    assert times["time_data_s"] == pytest.approx(0.1) and times["n_steps"] == 40


def test_table_reports_the_change_of_the_full_frame_rmse_against_the_paper():
    metric = lambda rmse: {"rmse": 1.0, "mae": 1.0, "dense_rmse": rmse, "dense_mae": 1.0, "top_rmse": 1.0, "top_mae": 1.0}
    records = {("static", "paper"): {"metrics": metric(10000.0), "time_compute_s": 1.0, "time_data_s": 0.1, "n_steps": 5},
               ("static", "ssim"): {"metrics": metric(8500.0), "time_compute_s": 1.2, "time_data_s": 0.1, "n_steps": 5}}
    table = loss_study.results_table(records, "static", {"ssim": {"ratio_to_paper": 1.25, "median_s": 2.5}})
    ssim_row = next(line for line in table.splitlines() if line.startswith("| ssim "))
    assert "-15.0 %" in ssim_row and "1.25x (2.50 s)" in ssim_row


def test_dry_run_generates_nothing_and_a_result_of_other_options_is_not_reused(tmp_path, capsys):
    """--dry-run prints the commands without generating a synthetic set; a result JSON trained with other
    options (the non-scaffold study's, say) is not reported as this study's."""
    import json
    out, cache = tmp_path / "out", tmp_path / "cache"
    out.mkdir()
    args = loss_study.parse_args(["--out", str(out), "--cache-dir", str(cache), "--dry-run", "--scaffold", "ipbasic",
                                  "--w-photo", "10"])
    root = loss_study.dataset_root("static", args)
    assert not cache.exists() or not list(cache.iterdir())
    stale = {"argv": loss_study.train_argv(root, args.result_dir / "static", "paper", loss_study.parse_args([])),
             "metrics": {"rmse": 1.0}}
    (out / "static__paper.json").write_text(json.dumps(stale))
    assert loss_study.run_variant("static", "paper", root, args) == {}  # dry run: the command, not the old record
    printed = capsys.readouterr().out
    assert "was trained with other options" in printed and "python main.py" in printed and "--scaffold ipbasic" in printed
