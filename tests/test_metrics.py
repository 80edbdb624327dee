"""Tests of metrics.py against hand-computed values and the devkit's per-image averaging."""
import math

import numpy as np
import pytest
import torch

from metrics import (METRIC_DIRECTION, METRIC_KEYS, MIN_PRED_DEPTH, MetricAccumulator, as_devkit_scores, devkit_fill,
                     compute_depth_metrics, format_metrics_table, is_better)
from tests.conftest import realdata

# Valid pixels (gt, pred): (2, 2.4), (4, 3), (5, 5); the gt = 0 pixel (pred 7) is ignored.
GT = np.array([[2.0, 4.0], [0.0, 5.0]])
PRED = np.array([[2.4, 3.0], [7.0, 5.0]])
EXPECTED = {
    "mae": (0.4 + 1.0 + 0.0) / 3 * 1000,                            # 466.667 mm
    "rmse": math.sqrt((0.16 + 1.0 + 0.0) / 3) * 1000,               # 621.825 mm
    "imae": (1 / 12 + 1 / 12 + 0.0) / 3 * 1000,                     # |1/2 - 1/2.4| = |1/4 - 1/3| = 1/12
    "irmse": math.sqrt((1 / 144 + 1 / 144) / 3) * 1000,             # 68.041 1/km
    "log_mae": (0.18232155679395 + 0.28768207245178) / 3,           # ln(2.4/2), ln(4/3)
    "log_rmse": math.sqrt((0.18232155679395 ** 2 + 0.28768207245178 ** 2) / 3),
    # e = (-0.18232, 0.28768, 0): mean e^2 = 0.0386674, mean e = 0.0351202
    "silog": 0.19347854787,
    "abs_rel": (0.4 / 2 + 1.0 / 4 + 0.0) / 3,                       # 0.15
    "sq_rel": (0.16 / 4 + 1.0 / 16 + 0.0) / 3,                      # 0.0341667
    "delta1": 2 / 3,                                                 # ratios 1.2, 1.333, 1
    "delta2": 1.0,
    "delta3": 1.0,
}


def _assert_metrics(got, expected, rel=1e-9):
    for key, value in expected.items():
        assert got[key] == pytest.approx(value, rel=rel, abs=1e-12), key


def test_hand_computed_example_numpy():
    metrics = compute_depth_metrics(PRED, GT)
    _assert_metrics(metrics, EXPECTED)
    assert metrics["n_pixels"] == 3
    assert set(metrics) == set(METRIC_KEYS) | {"n_pixels"}


def test_hand_literals_match_the_rounded_values():
    # Guard the expected values themselves against typos in the formulas above.
    assert EXPECTED["mae"] == pytest.approx(466.667, abs=1e-3)
    assert EXPECTED["rmse"] == pytest.approx(621.825, abs=1e-3)
    assert EXPECTED["imae"] == pytest.approx(55.5556, abs=1e-4)
    assert EXPECTED["irmse"] == pytest.approx(68.0414, abs=1e-4)
    assert EXPECTED["log_mae"] == pytest.approx(0.156668, abs=1e-6)
    assert EXPECTED["log_rmse"] == pytest.approx(0.196640, abs=1e-6)
    assert EXPECTED["sq_rel"] == pytest.approx(0.0341667, abs=1e-7)


def test_scaled_prediction_is_scale_invariant_only_for_silog():
    gt = np.array([[1.0, 3.0, 10.0]])
    metrics = compute_depth_metrics(2.0 * gt, gt)
    assert metrics["silog"] == pytest.approx(0.0, abs=1e-7)
    assert metrics["log_mae"] == pytest.approx(math.log(2.0))
    assert metrics["log_rmse"] == pytest.approx(math.log(2.0))
    assert metrics["abs_rel"] == pytest.approx(1.0)
    assert metrics["sq_rel"] == pytest.approx(1.0)
    assert metrics["mae"] == pytest.approx((1 + 3 + 10) / 3 * 1000)
    # 2 > 1.25^3 = 1.953: no pixel within any threshold
    assert (metrics["delta1"], metrics["delta2"], metrics["delta3"]) == (0.0, 0.0, 0.0)


def test_delta_threshold_is_strict():
    gt = np.array([[4.0, 4.0]])
    pred = np.array([[5.0, 3.2]])  # ratios 1.25 (exactly, not counted) and 1.25 (4 / 3.2)
    metrics = compute_depth_metrics(pred, gt)
    assert metrics["delta1"] == 0.0
    assert metrics["delta2"] == 1.0


def test_torch_and_numpy_agree_and_shapes():
    rng = np.random.default_rng(0)
    gt = np.where(rng.random((12, 20)) < 0.4, rng.uniform(1, 80, (12, 20)), 0.0).astype(np.float32)
    pred = rng.uniform(0.5, 90, (12, 20)).astype(np.float32)
    ref = compute_depth_metrics(pred, gt)
    for p, g in [(torch.from_numpy(pred), torch.from_numpy(gt)),
                 (torch.from_numpy(pred)[None], torch.from_numpy(gt)[None]),
                 (pred[None], gt[None])]:
        got = compute_depth_metrics(p, g)
        _assert_metrics(got, {k: ref[k] for k in METRIC_KEYS}, rel=1e-12)
        assert got["n_pixels"] == ref["n_pixels"] == int((gt > 0).sum())


def test_gradient_tensor_is_accepted():
    pred = torch.tensor([[2.4, 3.0], [7.0, 5.0]], requires_grad=True)
    _assert_metrics(compute_depth_metrics(pred, torch.from_numpy(GT)), EXPECTED, rel=1e-6)


def test_mask_restricts_pixels():
    mask = np.array([[True, False], [True, True]])  # drops the (4, 3) pixel
    metrics = compute_depth_metrics(PRED, GT, mask=mask)
    assert metrics["n_pixels"] == 2
    assert metrics["mae"] == pytest.approx((0.4 + 0.0) / 2 * 1000)
    assert metrics["rmse"] == pytest.approx(math.sqrt(0.16 / 2) * 1000)
    assert metrics["abs_rel"] == pytest.approx(0.2 / 2)
    assert metrics["delta1"] == 1.0


def test_nonpositive_prediction_is_finite():
    gt = np.array([[2.0, 4.0]])
    pred = np.array([[0.0, -3.0]])
    metrics = compute_depth_metrics(pred, gt)
    for key in METRIC_KEYS:
        assert math.isfinite(metrics[key]), key
    assert metrics["mae"] == pytest.approx(((2.0 - MIN_PRED_DEPTH) + (4.0 - MIN_PRED_DEPTH)) / 2 * 1000)
    assert metrics["imae"] == pytest.approx(((1 / MIN_PRED_DEPTH - 0.5) + (1 / MIN_PRED_DEPTH - 0.25)) / 2 * 1000)


def test_nan_prediction_raises():
    with pytest.raises(ValueError, match="pred"):
        compute_depth_metrics(np.array([[np.nan, 1.0]]), np.array([[2.0, 1.0]]))


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="pred"):
        compute_depth_metrics(np.ones((2, 3)), np.ones((3, 2)))
    with pytest.raises(ValueError, match="MetricAccumulator"):
        compute_depth_metrics(np.ones((2, 1, 3, 3)), np.ones((2, 1, 3, 3)))
    with pytest.raises(ValueError, match="mask"):
        compute_depth_metrics(np.ones((3, 3)), np.ones((3, 3)), mask=np.ones((2, 3), bool))


def test_empty_gt_single_image():
    metrics = compute_depth_metrics(np.ones((3, 3)), np.zeros((3, 3)))
    assert metrics["n_pixels"] == 0
    assert all(metrics[key] is None for key in METRIC_KEYS)


def test_accumulator_averages_per_image_not_pooled():
    # image A: one pixel, error 2 m; image B: three pixels, error 1 m each.
    gt = np.zeros((2, 1, 2, 2))
    pred = np.zeros((2, 1, 2, 2))
    gt[0, 0, 0, 0], pred[0, 0, 0, 0] = 10.0, 12.0
    gt[1, 0, 0, :], gt[1, 0, 1, 0] = 10.0, 10.0
    pred[1] = np.where(gt[1] > 0, 11.0, 0.0)
    acc = MetricAccumulator()
    per_image = acc.add(torch.from_numpy(pred), torch.from_numpy(gt))
    assert [m["mae"] for m in per_image] == pytest.approx([2000.0, 1000.0])
    mean = acc.mean()
    assert acc.count == 2 and mean["n_images"] == 2 and mean["n_skipped"] == 0
    assert mean["mae"] == pytest.approx(1500.0)     # pooled over pixels it would be 1250
    assert mean["rmse"] == pytest.approx(1500.0)    # pooled: sqrt(7 / 4) m = 1322.9 mm
    assert mean["abs_rel"] == pytest.approx((0.2 + 0.1) / 2)
    assert mean["n_pixels"] == 4


def test_accumulator_batch_equals_single_adds_and_add_metrics():
    rng = np.random.default_rng(3)
    gt = np.where(rng.random((3, 1, 8, 9)) < 0.5, rng.uniform(2, 50, (3, 1, 8, 9)), 0.0)
    pred = gt * rng.uniform(0.8, 1.2, gt.shape) + (gt == 0) * 5.0
    batch, singles, dicts = MetricAccumulator(), MetricAccumulator(), MetricAccumulator()
    batch.add(pred, gt)
    for i in range(3):
        singles.add(pred[i], gt[i])
        dicts.add_metrics(compute_depth_metrics(pred[i, 0], gt[i, 0]))
    for acc in (singles, dicts):
        for key in METRIC_KEYS:
            assert acc.mean()[key] == pytest.approx(batch.mean()[key], rel=1e-12), key
    per_image_mae = [compute_depth_metrics(pred[i], gt[i])["mae"] for i in range(3)]
    assert batch.mean()["mae"] == pytest.approx(sum(per_image_mae) / 3)


def test_accumulator_skips_images_without_gt():
    gt = np.zeros((3, 1, 2, 2))
    gt[0, 0, 0, 0] = 4.0
    gt[2, 0, 1, 1] = 8.0
    pred = np.full_like(gt, 5.0)
    acc = MetricAccumulator()
    acc.add(pred, gt)
    mean = acc.mean()
    assert acc.count == 2 and acc.n_skipped == 1 and mean["n_skipped"] == 1
    assert mean["mae"] == pytest.approx((1000.0 + 3000.0) / 2)
    assert all(math.isfinite(mean[key]) for key in METRIC_KEYS)


def test_accumulator_with_no_image():
    acc = MetricAccumulator()
    acc.add(np.ones((2, 2)), np.zeros((2, 2)))
    mean = acc.mean()
    assert mean["n_images"] == 0 and mean["n_skipped"] == 1
    assert all(mean[key] is None for key in METRIC_KEYS)


def test_accumulator_mask_and_bad_metrics():
    acc = MetricAccumulator()
    acc.add(PRED[None, None], GT[None, None], mask=np.array([[[[True, False], [True, True]]]]))
    assert acc.mean()["mae"] == pytest.approx(200.0)
    with pytest.raises(ValueError, match="n_pixels"):
        acc.add_metrics({"mae": 1.0})
    with pytest.raises(ValueError, match="missing"):
        acc.add_metrics({"mae": 1.0, "n_pixels": 4})


def test_metric_direction_and_is_better():
    assert set(METRIC_DIRECTION) == set(METRIC_KEYS)
    assert METRIC_DIRECTION["rmse"] == "min" and METRIC_DIRECTION["delta1"] == "max"
    assert is_better("rmse", 900.0, 1000.0) and not is_better("rmse", 1100.0, 1000.0)
    assert is_better("delta1", 0.99, 0.98) and not is_better("delta1", 0.97, 0.98)
    assert is_better("mae", 5.0, None)
    with pytest.raises(ValueError, match="metric"):
        is_better("accuracy", 1.0, 0.5)


def test_format_metrics_table_plain_and_markdown():
    metrics = compute_depth_metrics(PRED, GT)
    text = format_metrics_table({"ip_basic": metrics, "empty": compute_depth_metrics(PRED, 0 * GT)})
    lines = text.splitlines()
    assert len(lines) == 4
    assert "rmse [mm]" in lines[0] and "irmse [1/km]" in lines[0] and "delta1" in lines[0]
    assert lines[2].startswith("ip_basic") and "621.8" in lines[2] and "466.7" in lines[2]
    assert lines[3].startswith("empty") and " - " in lines[3]
    md = format_metrics_table([("a", metrics), ("b", metrics)], keys=["rmse", "mae"], markdown=True)
    md_lines = md.splitlines()
    assert md_lines[0] == "| name | rmse [mm] | mae [mm] |"
    assert md_lines[1] == "|---|---:|---:|"
    assert md_lines[2] == "| a | 621.8 | 466.7 |"
    single = format_metrics_table(metrics, keys=["delta1"])
    assert "0.6667" in single
    with pytest.raises(TypeError, match="dict_or_rows"):
        format_metrics_table(3)


def test_real_semidense_gt_scaled_prediction():
    folder = realdata("scadc_val_gt") / "vis" / "gt"
    from dataloaders.depth_io import read_depth_png
    paths = sorted(folder.glob("*.png"))
    if not paths:
        pytest.skip(f"no PNG in {folder}")
    acc = MetricAccumulator()
    for path in paths:
        gt = read_depth_png(path, expected_hw=(352, 1216))
        metrics = compute_depth_metrics(gt * 1.05, gt)
        valid = gt > 0
        assert metrics["n_pixels"] == int(valid.sum()) > 0.15 * gt.size
        assert metrics["abs_rel"] == pytest.approx(0.05, abs=1e-6)
        assert metrics["sq_rel"] == pytest.approx(0.0025, abs=1e-6)
        assert metrics["log_mae"] == pytest.approx(math.log(1.05), abs=1e-6)
        assert metrics["silog"] == pytest.approx(0.0, abs=1e-5)
        assert metrics["delta1"] == 1.0
        assert metrics["mae"] == pytest.approx(50.0 * float(gt[valid].astype(np.float64).mean()), rel=1e-5)
        # |1/gt - 1/(1.05 gt)| = (0.05 / 1.05) / gt
        assert metrics["imae"] == pytest.approx(
            1000 * 0.05 / 1.05 * float((1.0 / gt[valid].astype(np.float64)).mean()), rel=1e-5)
        acc.add_metrics(metrics)
    assert acc.count == len(paths) and acc.mean()["abs_rel"] == pytest.approx(0.05, abs=1e-6)


def test_large_values_are_rounded_like_their_column():
    text = format_metrics_table({"a": {"rmse": 14701.7, "mae": 9299.04}}, keys=["rmse", "mae"])
    assert text.splitlines()[2].split()[1:] == ["14702", "9299"]


def test_devkit_fill_follows_interpolate_background():
    depth = np.array([[0.0, 3.0, 0.0, 0.0, 5.0, 0.0],   # before / between / after the valid pixels
                      [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],   # no valid pixel, between valid rows
                      [2.0, 0.0, 9.0, 0.0, 0.0, 4.0],
                      [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]])  # below the last valid row: copies it
    filled = devkit_fill(depth)
    assert filled[0].tolist() == [3.0, 3.0, 3.0, 3.0, 5.0, 5.0]  # gap between 3 and 5 takes the smaller
    assert filled[1].tolist() == [0.0] * 6  # a hole row between valid rows stays a hole (the devkit's -1)
    assert filled[2].tolist() == [2.0, 2.0, 9.0, 4.0, 4.0, 4.0]
    assert filled[3].tolist() == filled[2].tolist()
    top = devkit_fill(np.array([[0.0, 0.0], [0.0, 7.0]]))
    assert top.tolist() == [[7.0, 7.0], [7.0, 7.0]]  # rows above the first valid row copy it


def test_devkit_scores_are_those_of_the_saved_png(tmp_path):
    from dataloaders.depth_io import read_depth_png, write_depth_png
    pred = np.array([[0.0, 12.3456, 300.0], [np.nan, 1e-4, 80.0]], np.float32)
    write_depth_png(tmp_path / "p.png", pred)
    expected = devkit_fill(read_depth_png(tmp_path / "p.png"))
    assert np.array_equal(as_devkit_scores(pred), expected)
    assert expected[0, 2] == 65535 / 256  # clipped as the PNG clips
    assert expected[0, 0] == expected[0, 1] == round(12.3456 * 256) / 256  # hole filled from its neighbour
    assert expected[1, 0] == expected[1, 1] == 80.0  # NaN and 0.1 mm (stored as 0) are holes
    tensor = as_devkit_scores(torch.from_numpy(pred)[None, None])
    assert tensor.shape == (1, 1, 2, 3) and tensor.dtype == torch.float32
    assert np.array_equal(tensor[0, 0].numpy(), expected.astype(np.float32))
