"""experiments/selfsup_diagnosis.py: a network's error at the input LiDAR's pixels and between them."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

from tests.test_main import tiny_dataset_root

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import selfsup_diagnosis  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_thread")


def test_a_pass_through_is_exact_at_the_lidar_and_wrong_between():
    gt = torch.full((1, 1, 8, 10), 10.0)
    sparse = torch.zeros_like(gt)
    sparse[..., 3::2, ::2] = 10.0  # rows 3, 5, 7
    pred = torch.where(sparse > 0, sparse, torch.full_like(gt, 12.0))  # the input at its points, 2 m off elsewhere
    parts = selfsup_diagnosis.error_parts(pred, gt, sparse)
    assert parts["at_sq"] == 0 and parts["at_n"] == 15 and parts["off_n"] == 80 - 15
    assert parts["off_abs"] == pytest.approx(2.0 * 65) and parts["off_sq"] == pytest.approx(4.0 * 65)
    assert parts["d2_sum"] > 0  # spikes: a smooth map (the constant) has none
    flat = selfsup_diagnosis.error_parts(torch.full_like(gt, 11.0), gt, sparse)
    assert flat["d2_sum"] == 0 and flat["at_abs"] == pytest.approx(15.0)
    row = selfsup_diagnosis.summary_row("x", parts)
    assert row.startswith("| x | 0 / 0 | 2000 / 2000 |")


def test_a_missing_checkpoint_is_one_line_rc_2(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        selfsup_diagnosis.main(["--checkpoint", str(tmp_path / "none.pth")])
    assert exit_info.value.code == 2 and "none.pth: no such file" in capsys.readouterr().err


def test_it_measures_a_checkpoint_on_the_validation_frames(tmp_path_factory, tmp_path, capsys):
    import main
    root = tiny_dataset_root(tmp_path_factory)
    assert main.main(["--data-folder", str(root), "-m", "dense", "-i", "rgbd", "-l", "18", "--width", "8",
                      "--epochs", "1", "-b", "2", "--max-train-samples", "2", "--max-val-samples", "2",
                      "--crop", "32", "64", "--no-tensorboard", "--no-progress", "-w", "0", "--cpu", "--threads", "1",
                      "--vis-samples", "0", "--result-dir", str(tmp_path), "--run-name", "r"]) == 0
    capsys.readouterr()
    assert selfsup_diagnosis.main(["--checkpoint", str(tmp_path / "r" / "last.pth"), "--data-folder", str(root),
                                   "--max-val-samples", "2"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("2 validation frames") and lines[-2].startswith("| nearest-neighbour fill | ")
    assert lines[-1].startswith(f"| {tmp_path / 'r' / 'last.pth'} | ")
