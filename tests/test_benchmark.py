"""Smoke tests of scripts/benchmark.py at tiny sizes: it runs and emits the JSON it documents.

No timing is asserted (speed is reported by the script, not tested); the checks are on structure,
on the FLOP bookkeeping and on the numeric side of autocast.
"""
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from benchmarks import network, peak, report

REPO_ROOT = Path(__file__).resolve().parents[1]
SCRIPT = REPO_ROOT / "scripts" / "benchmark.py"

TINY = ["--height", "32", "--width", "32", "--layers", "18", "--iters", "1", "--warmup", "0",
        "--gemm-size", "128", "--json"]


def run_script(*args: str, timeout: float = 120) -> dict:
    """Run the benchmark; returns its JSON (stdout), failing with its stderr on a non-zero exit."""
    done = subprocess.run([sys.executable, str(SCRIPT), *args], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO_ROOT)
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout)


def assert_timed_case(row: dict) -> None:
    """A CPU case as the JSON documents it: timings, FLOP rates against both peaks, memory."""
    assert "error" not in row, row.get("error")
    for key in ("median_s", "min_s", "cpu_median_s", "samples_per_s", "achieved_flops_per_s", "fraction_of_peak",
                "fraction_of_run_peak", "fraction_of_peak_cpu_time", "cpu_utilisation", "peak_mem_mib",
                "base_mem_mib"):
        assert math.isfinite(row[key]) and row[key] > 0, (key, row[key])
    assert row["min_s"] <= row["median_s"] and len(row["times_s"]) == 1
    assert row["peak_dtype"] in ("fp32", "bf16")
    assert row["local_peak"]["n"] == 128 and row["local_peak"]["flops_per_s"] > 0  # re-measured in the case
    assert row["achieved_flops_per_s"] == pytest.approx(row["flops"] / row["median_s"])


def test_levers_section_inline():
    # modality "d" (width 32): 4x fewer FLOPs, as bf16 convolutions are slow on CPUs without AMX
    out = run_script("--sections", "levers", "--modality", "d", "--no-isolate", "--no-compile",
                     "--lever-modes", "infer,train", "--levers", "amp_bf16,channels_last", *TINY, timeout=300)
    assert set(out) >= {"config", "machine", "peaks", "flops", "levers", "targets"}
    assert out["machine"]["device"] == "cpu" and "amx_bf16" in out["machine"]["cpu_flags"]
    assert out["peaks"]["fp32"]["n"] == 128 and out["peaks"]["bf16"]["flops_per_s"] > 0
    flops = out["flops"]
    assert 2.5 < flops["train_step"] / flops["forward"] < 3.5  # backward ~ 2x forward for convs
    for mode in ("infer", "train"):
        rows = out["levers"][mode]
        assert list(rows) == ["fp32", "amp_bf16", "channels_last"]  # --levers filters, baseline kept
        for row in rows.values():
            assert_timed_case(row)
            assert row["speedup"] > 0
        assert rows["amp_bf16"]["peak_dtype"] == "bf16" and rows["fp32"]["speedup"] == 1.0
    accuracy = out["levers"]["amp_accuracy"]["bf16"]
    assert 0 < accuracy["rel_rmse"] < 0.1  # bf16 differs from fp32, but only by its precision
    assert accuracy["fp32_rms_m"] > 0
    names = {t["target"] for t in out["targets"]}
    assert {"amp_forward_speedup", "amp_train_speedup"} <= names
    assert all("target is for 352 x 1216" in t["detail"] for t in out["targets"])


def test_model_section_in_isolated_processes():
    out = run_script("--sections", "model", "--modality", "d", *TINY)
    assert {"fp32_forward_peak_fraction", "fp32_train_peak_fraction"} <= {t["target"] for t in out["targets"]}
    for mode in ("infer", "train"):
        row = out["model"][mode]
        assert_timed_case(row)
        assert row["mem_kind"] == "rss_hwm"
        assert row["peak_mem_mib"] >= row["base_mem_mib"] * 0.5


def test_data_and_train_sections_on_a_generated_synthetic_set(tmp_path):
    out = run_script("--sections", "data", "--train-seconds", "1", "--no-isolate", "--cache-dir", str(tmp_path),
                     "--synthetic-hw", "32", "96", "--synthetic-frames", "12", "--data-samples", "2",
                     "--pnp-pairs", "1", "--layers", "18", "--json", timeout=180)
    loader = out["data"]["loader"]
    for name in ("sparse_only", "photo_no_cache", "photo_cold_epoch1", "photo_epoch2", "photo_warm_replay_epoch1"):
        assert loader[name]["n_samples"] == 2 and loader[name]["samples_per_s"] > 0
    assert loader["photo_warm_replay_epoch1"]["new_cache_entries"] == 0  # same draws: all poses cached
    assert loader["photo_epoch2"]["new_cache_entries"] >= 0
    pnp = out["data"]["pnp"]
    assert pnp["image_hw"] == [32, 96]
    for method in ("sift", "orb"):
        assert pnp[method]["median_s"] > 0 and 0 <= pnp[method]["success_rate"] <= 1
    train = out["train_run"]
    assert "error" not in train, train.get("error")
    assert train["steps"] >= 1 and math.isfinite(train["loss"]) and train["image_hw"] == [32, 96]
    assert "pose_cache_epoch2_speedup" in {t["target"] for t in out["targets"]}
    assert any(path.name.startswith("synthetic_kitti_") for path in tmp_path.iterdir())


def test_unknown_lever_is_a_clear_error():
    done = subprocess.run([sys.executable, str(SCRIPT), "--sections", "levers", "--levers", "warp_drive"],
                          capture_output=True, text=True, timeout=60, cwd=REPO_ROOT)
    assert done.returncode == 2
    assert "--levers" in done.stderr and "warp_drive" in done.stderr


def test_train_flops_include_the_backward_and_scale_with_batch():
    forward = network.count_flops("rgbd", 18, 1, 32, 64, train=False)
    assert network.count_flops("rgbd", 18, 2, 32, 64, train=False) == 2 * forward
    assert network.count_flops("rgbd", 18, 1, 32, 64, train=True) > 2.5 * forward
    # the first conv alone: 2 x (1 x 16 + 3 x 48) x 9 MACs per pixel
    assert forward > 2 * (16 + 3 * 48) * 9 * 32 * 64


def test_make_batch_shapes_units_and_density():
    batch = network.make_batch("rgbd", 2, 64, 96, "cpu", seed=0, channels_last=True)
    assert batch["d"].shape == (2, 1, 64, 96) and batch["rgb"].shape == (2, 3, 64, 96)
    valid = batch["d"] > 0
    assert 0.02 < valid.float().mean() < 0.08
    assert batch["d"][valid].min() >= 1.0 and batch["d"].max() <= network.MAX_DEPTH_M
    assert 0 <= batch["rgb"].min() and batch["rgb"].max() <= 255
    assert batch["rgb"].is_contiguous(memory_format=torch.channels_last)


def test_targets_compare_against_thresholds():
    results = {"model": {"infer": {"fraction_of_peak": 0.75}, "train": {"fraction_of_peak": 0.5}},
               "levers": {"infer": {"fp32": {"speedup": 1.0}, "amp_bf16": {"speedup": 0.5},
                                    "channels_last+amp_bf16": {"speedup": 3.5},
                                    "compile+channels_last+amp_bf16": {"speedup": 9.0}}},
               "data": {"loader": {"speedup_epoch2_vs_cold": 1.2, "speedup_warm_replay_vs_cold": 6.0}}}
    rows = {t["target"]: t for t in report.evaluate_targets(results, (352, 1216))}
    assert rows["fp32_forward_peak_fraction"]["met"] and not rows["fp32_train_peak_fraction"]["met"]
    amp = rows["amp_forward_speedup"]
    assert amp["value"] == 3.5 and amp["met"] and "channels_last+amp_bf16" in amp["detail"]  # eager only
    assert "amp_train_speedup" not in rows  # not measured, not reported
    assert not rows["pose_cache_epoch2_speedup"]["met"]


def test_gemm_peak_is_a_positive_rate():
    measured = peak.measure_gemm_peak(torch.float32, "cpu", size=64, n_repeat=2)
    assert measured["n"] == 64 and measured["flops_per_s"] > 0 and measured["dtype"] == "float32"


@pytest.mark.parametrize("amp, device, expected", [(None, "cpu", "fp32"), ("bf16", "cpu", "bf16")])
def test_peak_dtype_follows_the_compute_dtype(amp, device, expected):
    assert peak.compute_dtype_key(amp, device) == expected


def test_poses_section_on_a_generated_raw_drive(tmp_path):
    """The poses section (feature reuse, pose tables, loader with / without them) on a tiny synthetic raw drive
    standing in for the real frames; the OXTS accuracy part is skipped when its folder is absent."""
    from synthetic import SyntheticConfig, generate_dataset
    generate_dataset(tmp_path / "syn", SyntheticConfig(n_drives=2, n_frames=12, height=96, width=320, workers=1,
                                                       velodyne_bin=True))
    date = tmp_path / "syn" / "kitti_raw" / "2011_09_26"
    out = run_script("--sections", "poses", "--pose-drive", str(date / "2011_09_26_drive_0001_sync"),
                     "--pose-calib", str(date), "--pose-n-frames", "8", "--pose-samples", "2",
                     "--oxts-data", str(tmp_path / "no_oxts"), "--json", timeout=180)
    poses = out["poses"]
    for method in ("sift", "orb"):
        row = poses[method]
        assert row["image_hw"] == [96, 320] and row["n_frames"] == 7 and row["n_pairs"] == 30  # frame 7 is val
        assert row["identical_fraction"] == 1.0  # reused features: the per-pair poses, bit for bit
        assert row["per_frame"]["detections_per_pair"] == pytest.approx(7 / 30)  # each frame detected once
        assert row["speedup_per_core"] > 0 and row["per_pair"]["pairs_per_cpu_s"] > 0
    assert poses["sift"]["table_identical_fraction"] == 1.0
    loader = poses["loader"]
    assert loader["with_table"]["table_hits"] >= 2 and loader["with_table"]["table_misses"] == 0
    for name in ("with_table", "without_table", "per_pair_cache"):
        assert loader[name]["n_samples"] == 2 and loader[name]["samples_per_s"] > 0
    assert loader["per_pair_cache"]["cache_entries"] >= 1
    assert poses["kitti_estimate"]["pairs"] == 85_898 * 6 and poses["kitti_estimate"]["hours"] > 0
    assert "skipped" in poses["accuracy"]
    targets = {t["target"]: t for t in out["targets"]}
    assert {"feature_reuse_speedup_per_core", "table_poses_identical_fraction", "table_sample_load_s",
            "kitti_precompute_hours_16_cores"} <= set(targets)
    assert targets["table_sample_load_s"]["direction"] == "<=" and targets["table_poses_identical_fraction"]["met"]


def test_pose_targets_upper_bounds():
    results = {"poses": {"sift": {"speedup_per_core": 2.0, "speedup_wall": 3.0, "image_hw": [375, 1242], "n_pairs": 10,
                                  "table_identical_fraction": 0.9},
                         "loader": {"with_table": {"mean_s": 0.08, "median_s": 0.07, "image_hw": [352, 1216]}},
                         "kitti_estimate": {"hours": 2.5, "hours_by_wall": 3.0, "pairs": 515388, "cores": 16}}}
    rows = {t["target"]: t for t in report.evaluate_targets(results, (352, 1216))}
    assert not rows["feature_reuse_speedup_per_core"]["met"] and not rows["table_poses_identical_fraction"]["met"]
    assert rows["table_sample_load_s"]["met"]  # 0.08 s <= 0.1 s
    assert not rows["kitti_precompute_hours_16_cores"]["met"]  # 2.5 h > 2 h
