"""experiments/photometric_signal.py: the photometric loss's preference among depths, by region."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.test_main import tiny_dataset_root

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
import photometric_signal  # noqa: E402

pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def tiny_root(tmp_path_factory):
    return tiny_dataset_root(tmp_path_factory)


def test_regions_split_at_the_top_lidar_row():
    sparse = np.zeros((6, 4), np.float32)
    sparse[2, 1] = 5.0
    rows = photometric_signal.region_rows(sparse)
    assert rows["above"] == slice(0, 2) and rows["lidar"] == slice(2, None)
    assert photometric_signal.region_rows(np.zeros((3, 3)))["above"] == slice(0, 3)  # no LiDAR: all "above"


def test_without_translation_no_depth_is_preferred_and_parallax_is_zero():
    gen = torch.Generator().manual_seed(0)
    rgb = 255 * torch.rand(3, 24, 32, generator=gen)
    sparse = torch.zeros(1, 24, 32)
    sparse[:, 8::3, ::3] = 10.0
    sample = {"rgb": rgb, "rgb_near": rgb.clone(), "d": sparse, "pose": torch.eye(4),
              "K": torch.tensor([[30.0, 0, 16], [0, 30.0, 12], [0, 0, 1]])}
    stats = photometric_signal.sample_errors(sample)
    for region in ("lidar", "above"):
        assert stats[region]["parallax"] == pytest.approx(0.0, abs=1e-4)
        errors = [stats[region][f"x{s:g}"] for s in photometric_signal.SCALES]
        assert max(errors) == pytest.approx(0.0, abs=1e-3) and stats[region]["nowarp"] == 0.0


def test_a_translated_plane_is_warped_best_at_its_true_depth():
    # A textured fronto-parallel plane at 10 m; the nearby camera is 1 m to the right, so with
    # fx = 30 px every pixel moves 3 px (u_near = u + fx t_x / z): the fill (10 m) x 1 must win.
    gen = torch.Generator().manual_seed(1)
    rgb = 255 * torch.rand(3, 24, 40, generator=gen)
    near = torch.roll(rgb, shifts=3, dims=2)
    sparse = torch.zeros(1, 24, 40)
    sparse[:, 6::3, ::2] = 10.0
    pose = torch.eye(4)
    pose[0, 3] = 1.0
    sample = {"rgb": rgb, "rgb_near": near, "d": sparse, "pose": pose,
              "K": torch.tensor([[30.0, 0, 20], [0, 30.0, 12], [0, 0, 1]])}
    near_plane = torch.full((1, 1, 24, 40), 5.0)  # a network that puts the plane at half its depth
    stats = photometric_signal.sample_errors(sample, predictions={"net": near_plane})["lidar"]
    errors = {s: stats[f"x{s:g}"] for s in photometric_signal.SCALES}
    assert stats["net"] == pytest.approx(errors[0.5])
    assert min(errors, key=errors.get) == 1.0 and errors[1.0] < 1e-3 < errors[0.8]
    assert stats["parallax"] == pytest.approx(3.0, abs=1e-3) and stats["nowarp"] > 10 * errors[1.0]
    table = photometric_signal.summarise([{"lidar": stats}], models=("net",))
    assert "| lidar | 1 |" in table and "x1: 1" in table and "| net |" in table.splitlines()[0] + " |"
    names = photometric_signal.model_names([Path("a/best.pth"), Path("b/best.pth"), Path("c/x.pth")])
    assert list(names) == ["a/best", "b/best", "x"]


def test_runs_on_a_dataset_and_refuses_a_missing_folder(tiny_root, capsys):
    assert photometric_signal.main(["--data-folder", str(tiny_root), "--samples", "3", "--threads", "1"]) == 0
    assert "pairs measured" in capsys.readouterr().out  # the tiny 32 x 128 frames defeat PnP: all skipped
    assert photometric_signal.main(["--data-folder", str(tiny_root / "missing"), "--samples", "2"]) == 2
    assert "missing" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        photometric_signal.main(["--data-folder", str(tiny_root), "--checkpoint", str(tiny_root / "none.pth")])
    assert "--checkpoint" in capsys.readouterr().err


def plane_pair(lidar_depth: float):
    """The translated 10 m plane of the test above, its LiDAR reading ``lidar_depth`` metres."""
    gen = torch.Generator().manual_seed(1)
    rgb = 255 * torch.rand(3, 24, 40, generator=gen)
    sparse = torch.zeros(1, 24, 40)
    sparse[:, 6::3, ::2] = lidar_depth
    pose = torch.eye(4)
    pose[0, 3] = 1.0
    return {"rgb": rgb, "rgb_near": torch.roll(rgb, shifts=3, dims=2), "d": sparse, "pose": pose,
            "K": torch.tensor([[30.0, 0, 20], [0, 30.0, 12], [0, 0, 1]])}


def test_the_lidar_scale_optimum_finds_a_lidar_that_reads_too_near():
    exact = photometric_signal.lidar_scale_curves(plane_pair(10.0))
    assert list(exact) == ["10-20 m", "10-20 m, auto-mask keeps"]  # bands are [low, high); nothing looks static
    assert exact["10-20 m"][1] == exact["10-20 m, auto-mask keeps"][1]
    table = photometric_signal.summarise_lidar_scales([exact])
    assert "| 10-20 m |" in table and "x1.000 |" in table
    near = photometric_signal.lidar_scale_curves(plane_pair(9.6))  # 4 % short: the optimum is x 10 / 9.6
    curve, n_points = near["< 10 m"]
    optimum = photometric_signal.parabola_minimum(photometric_signal.FINE_SCALES, curve / n_points)
    assert optimum == pytest.approx(10 / 9.6, abs=0.01)
    assert photometric_signal.parabola_minimum((1.0, 1.1, 1.2), np.array([3.0, 2.0, 1.0])) == 1.2  # at an end
    assert photometric_signal.parabola_minimum((1.0, 1.1, 1.2), np.array([2.0, 1.0, 2.0])) == pytest.approx(1.1)


def test_the_lidar_scale_table_splits_off_the_pixels_the_automask_drops():
    pair = plane_pair(10.0)
    pair["rgb_near"] = pair["rgb"].clone()  # nothing moved in the image: every pixel looks static
    curves = photometric_signal.lidar_scale_curves(pair)
    assert list(curves) == ["10-20 m", "10-20 m, auto-mask drops"]
    assert curves["10-20 m"][1] == curves["10-20 m, auto-mask drops"][1] > 0
    table = photometric_signal.summarise_lidar_scales([curves])
    assert "| 10-20 m, auto-mask drops |" in table and "auto-mask keeps" not in table
