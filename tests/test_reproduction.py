"""Tests of the reproduction machinery: input sparsification (dataloaders/sparsify.py and the loader's
``sparsify`` option), the elevation-angle beam assignment (synthetic and real KITTI frames), the
power-law fit, the table writer's empty-cell rule, the log-log plot, and the baseline evaluation.

Data: the tiny synthetic set of tests/test_main.py (2 drives x 14 frames at 40 x 128, 16 beams),
shared through the session's generator cache; real frames from ../shared/realdata (skipped if absent).
"""
from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from dataloaders.kitti_loader import KittiDepth, LoaderConfig
from dataloaders.sparsify import (HDL64E_ELEVATIONS_DEG, SparsifySpec, assign_beams_by_elevation,
                                  default_lidar_from_camera, frame_rng, lidar_from_camera, parse_sparsify,
                                  point_elevations, sparsify_depth)
from dataloaders.transforms import subsample_beams
from tests.conftest import realdata

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "scripts"))
import experiment_utils as xu  # noqa: E402

TINY_SYNTHETIC = dict(n_drives=2, n_frames=14, height=40, width=128, workers=1)
FULL_CROP = (40, 128)


@pytest.fixture(scope="session")
def tiny_root(tmp_path_factory):
    from synthetic import SyntheticConfig, ensure_synthetic_dataset
    return ensure_synthetic_dataset(tmp_path_factory.getbasetemp() / "s2d_synthetic_cache",
                                    SyntheticConfig(**TINY_SYNTHETIC))


def tiny_config(**kwargs) -> LoaderConfig:
    return LoaderConfig(**{"hflip": False, "jitter": 0.0, "crop_hw": FULL_CROP, **kwargs})


# ============================================================================ specs and the sparsifier

def test_parse_sparsify_accepts_the_three_kinds_and_names_bad_specs():
    assert parse_sparsify("beams:8") == SparsifySpec("beams", 8)
    assert parse_sparsify("uniform:2000") == SparsifySpec("uniform", 2000)
    spec = parse_sparsify("uniform_match_beams:4")
    assert spec.needs_beams and spec.tag == "uniform_match_beams4" and str(spec) == "uniform_match_beams:4"
    assert not parse_sparsify("uniform:5").needs_beams
    assert parse_sparsify(None) is None
    for bad in ("beams", "beams:0", "lines:8", "beams:-2", "beams:8:1"):
        with pytest.raises(ValueError, match="sparsify spec"):
            parse_sparsify(bad)
    with pytest.raises(ValueError, match="LoaderConfig.sparsify"):
        LoaderConfig(sparsify="beams:zero")


def ring_map(n_beams: int = 8, width: int = 50) -> tuple[np.ndarray, np.ndarray]:
    """A depth map (metres) with one row per beam and its beam index (k + 1), some holes."""
    depth = np.zeros((n_beams * 2, width), np.float32)
    beam = np.zeros(depth.shape, np.uint8)
    for k in range(n_beams):
        depth[2 * k, ::2] = 5.0 + k
        beam[2 * k, :] = k + 1  # labels also where there is no depth: they must be ignored
    return depth, beam


def test_beams_keep_evenly_spaced_scan_lines_and_uniform_matches_their_count():
    depth, beam = ring_map()
    rng = np.random.default_rng(0)
    kept = sparsify_depth(depth, parse_sparsify("beams:2"), rng, beam, n_beams_total=8)
    rows = np.flatnonzero((kept > 0).any(axis=1))
    assert list(rows) == [0, 8]  # beams 0 and 4
    assert np.array_equal(kept[rows], depth[rows])
    matched = sparsify_depth(depth, parse_sparsify("uniform_match_beams:2"), rng, beam, n_beams_total=8)
    assert np.count_nonzero(matched) == np.count_nonzero(kept)
    assert set(np.unique(matched[matched > 0])) <= set(np.unique(depth[depth > 0]))
    assert np.all((matched == 0) | (matched == depth))
    assert len(np.flatnonzero((matched > 0).any(axis=1))) > 2  # spread over more than the two lines
    uniform = sparsify_depth(depth, parse_sparsify("uniform:7"), rng)
    assert np.count_nonzero(uniform) == 7
    with pytest.raises(ValueError, match="only 8 beams"):
        sparsify_depth(depth, parse_sparsify("beams:9"), rng, beam, n_beams_total=8)
    with pytest.raises(ValueError, match="beam index"):
        sparsify_depth(depth, parse_sparsify("beams:2"), rng)


def test_frame_rng_is_fixed_per_frame_and_differs_between_frames():
    a = frame_rng(3, "drive/image_02/0000000005").integers(1 << 30, size=4)
    b = frame_rng(3, "drive/image_02/0000000005").integers(1 << 30, size=4)
    c = frame_rng(3, "drive/image_02/0000000006").integers(1 << 30, size=4)
    d = frame_rng(4, "drive/image_02/0000000005").integers(1 << 30, size=4)
    assert np.array_equal(a, b) and not np.array_equal(a, c) and not np.array_equal(a, d)


# ============================================================================ the loader option

def test_loader_sparsifies_by_beam_index_and_uniform_matches_the_count(tiny_root):
    full = KittiDepth(tiny_root, "train", tiny_config(with_beam=True))
    lines = KittiDepth(tiny_root, "train", tiny_config(with_beam=True, sparsify="beams:4"))
    uniform = KittiDepth(tiny_root, "train", tiny_config(sparsify="uniform_match_beams:4"))
    assert lines.n_beams_total == 16  # from dataset_info.json
    for index in (0, len(full) - 1):
        d_full, beam_full = full[index]["d"][0].numpy(), full[index]["beam"][0].numpy()
        sample = lines[index]
        d_lines = sample["d"][0].numpy()
        expected = subsample_beams(d_full, np.where(d_full > 0, beam_full, 0).astype(np.uint8), 4, 16)
        assert np.array_equal(d_lines, expected)
        assert set(np.unique(sample["beam"][0].numpy()[d_lines > 0]).astype(int)) <= {1, 5, 9, 13}
        assert np.all(sample["beam"][0].numpy()[d_lines == 0] == 0)
        d_uniform = uniform[index]["d"][0].numpy()
        assert "beam" not in uniform[index]  # loaded for the count only
        assert np.count_nonzero(d_uniform) == np.count_nonzero(d_lines) > 0
        assert np.all((d_uniform == 0) | (d_uniform == d_full))
        assert not np.array_equal(d_uniform > 0, d_lines > 0)
    uniform.set_epoch(5)  # a frame's thinned LiDAR is the same in every epoch
    assert np.array_equal(uniform[0]["d"].numpy(), KittiDepth(tiny_root, "train", uniform.config)[0]["d"].numpy())


def test_loader_refuses_beams_on_the_synthetic_selection(tiny_root):
    with pytest.raises(ValueError, match="--val full"):
        KittiDepth(tiny_root, "select", tiny_config(sparsify="beams:4"))
    sample = KittiDepth(tiny_root, "select", LoaderConfig(sparsify="uniform:10"))[0]
    assert np.count_nonzero(sample["d"].numpy()) <= 10


class FixedPose:
    """A pose estimator that always succeeds with a 1 m forward translation."""

    def estimate(self, rgb_cur, depth_cur, rgb_near, K):
        from dataloaders.pose_estimator import PoseResult
        T = np.eye(4)
        T[2, 3] = -1.0
        return PoseResult(T=T, success=True, n_matches=50, n_inliers=40, reason="ok")


def test_pose_cache_keys_of_sparsified_runs_carry_the_level(tiny_root, tmp_path):
    config = tiny_config(with_near=True, sparsify="beams:2", pose_cache_dir=str(tmp_path / "cache"))
    KittiDepth(tiny_root, "train", config, pose_estimator=FixedPose())[0]
    names = [p.name for p in (tmp_path / "cache").glob("*.json")]
    assert names and all(name.endswith("__beams2.json") for name in names)
    stats = xu.pnp_success_rate(tmp_path / "cache")
    assert stats["n_pairs"] == len(names) and stats["rate"] == 1.0


# ============================================================================ beams from elevation angles

def test_elevation_assignment_recovers_the_synthetic_beam_index(tiny_root):
    from synthetic import SyntheticConfig
    lidar = SyntheticConfig(**TINY_SYNTHETIC).resolved_lidar()
    nominal = np.linspace(lidar.elev_max_deg, lidar.elev_min_deg, lidar.n_beams)
    dataset = KittiDepth(tiny_root, "val", tiny_config(with_beam=True, cameras=("image_02",)))
    T = default_lidar_from_camera(lidar.mount_cam_xyz)
    for index in (0, len(dataset) // 2):
        sample = dataset[index]
        d, beam = sample["d"][0].numpy(), sample["beam"][0].numpy().astype(np.uint8)
        estimated = assign_beams_by_elevation(d, sample["K"].numpy(), T, nominal_deg=nominal)
        valid = d > 0
        assert np.all(estimated[~valid] == 0)
        assert np.mean(estimated[valid] == beam[valid]) > 0.95


def test_elevation_assignment_rejects_unsorted_laser_angles():
    depth, _ = ring_map()
    with pytest.raises(ValueError, match="decreasing"):
        assign_beams_by_elevation(depth, np.eye(3), nominal_deg=np.array([0.0, 1.0]))


def real_frames():
    root = realdata("packnet_kitti_tiny") / "2011_09_26"
    drive = root / "2011_09_26_drive_0023_sync" / "proj_depth" / "velodyne" / "image_03"
    files = sorted(drive.glob("*.npz"))
    if not files:
        pytest.skip(f"no LiDAR npz files in {drive}")
    return root, files


def test_elevation_assignment_on_real_kitti_sweeps_matches_the_recorded_lasers():
    """On a real drive the laser model is fitted on (udacity) and on another drive (kitti_dc_gt's 0035): the
    elevation-based index of the projected points against the lasers in the raw sweep's order."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
    import beam_assignment as ba
    from dataloaders.calibration import read_projection, velo_to_image
    cases = [(realdata("udacity_sfnd_kitti") / "2011_09_26", realdata("packnet_kitti_tiny") / "2011_09_26"),
             (realdata("kitti_dc_gt") / "kitti_raw" / "2011_09_26" / "2011_09_26_drive_0035_sync",
              realdata("kitti_dc_gt") / "kitti_raw" / "2011_09_26")]
    for drive, calib in cases:
        scans = sorted((drive / "velodyne_points" / "data").glob("*.bin"))[:2]
        if not scans:
            pytest.skip(f"no raw sweeps under {drive}")
        cam_to_cam, velo_to_cam = calib / "calib_cam_to_cam.txt", calib / "calib_velo_to_cam.txt"
        P, K = velo_to_image(cam_to_cam, velo_to_cam), read_projection(cam_to_cam, "image_02")[:, :3]
        T = lidar_from_camera(cam_to_cam, velo_to_cam, "image_02")
        for path in scans:
            points = ba.load_velodyne_bin(path)
            depth, truth = ba.project_with_labels(points, ba.lasers_from_sequence(points), P)
            valid = depth > 0
            right = np.mean(assign_beams_by_elevation(depth, K, T)[valid] == truth[valid])
            nominal = np.mean(assign_beams_by_elevation(depth, K, T, nominal_deg=HDL64E_ELEVATIONS_DEG)[valid]
                              == truth[valid])
            assert right > 0.8 and nominal < 0.5, (path, right, nominal)  # measured 0.84-0.92 and 0.06-0.3
            share = np.count_nonzero(subsample_beams(depth, truth, 16, 64)) / np.count_nonzero(depth)
            assert 0.2 < share < 0.33


def test_calibrated_transform_maps_the_lidar_origin_behind_the_camera():
    root, _ = real_frames()
    T = lidar_from_camera(root / "calib_cam_to_cam.txt", root / "calib_velo_to_cam.txt", "image_02")
    origin_cam = np.linalg.inv(T) @ np.array([0.0, 0.0, 0.0, 1.0])
    assert origin_cam[2] == pytest.approx(-0.27, abs=0.05)  # 0.27 m behind
    assert origin_cam[1] == pytest.approx(-0.08, abs=0.03)  # 0.08 m above (y down)
    forward = T[:3, :3] @ np.array([0.0, 0.0, 1.0])  # camera z is roughly velodyne x
    assert forward[0] > 0.99


# ============================================================================ fit, tables, plot

def test_power_law_fit_recovers_exact_and_noisy_parameters():
    x = np.array([100.0, 300.0, 1000.0, 5000.0])
    c, p = xu.fit_power_law(x, 2.5e4 * x ** -0.4)
    assert c == pytest.approx(2.5e4, rel=1e-9) and p == pytest.approx(-0.4, abs=1e-12)
    noise = np.exp(np.random.default_rng(1).normal(0, 0.02, x.size))
    c, p = xu.fit_power_law(x, 2.5e4 * x ** -0.4 * noise)
    assert p == pytest.approx(-0.4, abs=0.05)
    for bad_x, bad_y in (([1.0, 2.0], [1.0, -1.0]), ([3.0, 3.0], [1.0, 2.0]), ([1.0], [1.0, 2.0])):
        with pytest.raises(ValueError):
            xu.fit_power_law(bad_x, bad_y)


def test_table_blanks_cells_equal_to_the_first_row_in_switch_columns_only():
    rows = [["d", "L2", "18", "1000"], ["d", "L1", "18", "1000"], ["gd", "L2", "34", "990"]]
    out = xu.blank_repeats(rows, columns=[1, 2])
    assert out[0] == rows[0]
    assert out[1] == ["d", "L1", "", "1000"]  # column 0 is not a switch column; the result column stays
    assert out[2] == ["gd", "", "34", "990"]
    table = xu.markdown_table(["input", "loss", "layers", "RMSE"], out)
    assert table.splitlines()[2] == "| d | L2 | 18 | 1000 |"
    assert table.splitlines()[3] == "| d | L1 |  | 1000 |"
    with pytest.raises(ValueError, match="cells"):
        xu.markdown_table(["a", "b"], [["1"]])


def test_loglog_plot_draws_curves_and_refuses_non_positive_values(tmp_path):
    curves = [xu.Curve("scan lines", [80, 320, 1280], [9000, 6000, 4000], fit=(5e4, -0.25)),
              xu.Curve("uniform", [80, 320, 1280], [7000, 5000, 3600], dashed=True)]
    path = xu.draw_loglog_plot(curves, tmp_path / "plot.png", "title", "points", "RMSE [mm]", size_wh=(640, 400))
    image = cv2.imread(str(path))
    assert image.shape == (400, 640, 3)
    for colour in xu.PLOT_COLOURS_BGR[:2]:  # both curves' colours appear
        assert np.any(np.all(np.abs(image.astype(int) - colour) < 8, axis=2))
    with pytest.raises(ValueError, match="positive"):
        xu.draw_loglog_plot([xu.Curve("bad", [0, 1], [1, 2])], tmp_path / "bad.png", "t", "x", "y")


def test_baselines_are_scored_on_the_sparsified_validation_frames(tiny_root):
    argv = ["--data-folder", str(tiny_root), "--val", "full", "--max-val-samples", "3", "--crop", "32", "96"]
    results, n_frames, n_points = xu.evaluate_baselines(argv)
    _, _, n_points_sparse = xu.evaluate_baselines(argv + ["--sparsify", "beams:4"])
    assert n_frames == 3 and 0 < n_points_sparse < 0.5 * n_points
    for key in xu.BASELINES:
        assert set(results[key]) == {"gt", "dense", "top"}
        assert results[key]["gt"]["n_images"] == 3 and results[key]["gt"]["rmse"] > 0


# ============================================================================ the scripts

def test_every_ablation_row_is_a_valid_main_py_configuration_that_changes_one_switch():
    import options
    import reproduce_ablation as ablation
    import wiring
    from model import DepthCompletionNet
    # switch columns (COLUMNS index) left filled in each row; with an image the width also sets the split
    expected = {"loss_l1": {1}, "resnet34": {2}, "no_skip": {3}, "width_half": {4}, "width_quarter": {4},
                "pairs4": {5}, "pairs3": {5}, "maxpool": {6}, "dropout_wd": {7}, "split_half": {8},
                "split_narrow": {4, 8}, "rgb": {9}}
    for modality in ("d", "gd"):
        rows = ablation.grid(modality, layers=18, width=16)
        assert len(rows) == (10 if modality == "d" else 13)
        cells = [ablation.setting_cells(setting) for _, setting in rows]
        blanked = xu.blank_repeats(cells, columns=range(1, len(ablation.COLUMNS)))
        for (name, setting), row in zip(rows[1:], blanked[1:]):
            args = options.parse_args(["-m", "dense", *ablation.setting_args(setting)])
            net = DepthCompletionNet(**wiring.model_kwargs(args))
            assert net.modality == setting["input"]
            filled = {i for i, cell in enumerate(row) if cell and i >= 1}
            want = expected[name] | ({8} if modality == "gd" and name.startswith("width") else set())
            assert filled == want, (modality, name, row)


@pytest.mark.slow
def test_sparsity_script_runs_end_to_end_on_the_tiny_set(tiny_root, tmp_path):
    import reproduce_sparsity
    argv = ["--data-folder", str(tiny_root), "--out", str(tmp_path), "--train-samples", "4", "--epochs", "1",
            "--val-samples", "2", "--train-crop", "32", "64", "--beams-total", "16", "--levels", "16", "4",
            "--self-inputs"]
    assert reproduce_sparsity.main(argv) == 0
    text = (tmp_path / "results" / "sparsity.md").read_text()
    assert "| d, supervised, scan lines |" in text and "IP-Basic, uniform" in text
    assert cv2.imread(str(tmp_path / "results" / "sparsity_loglog.png")) is not None
    assert reproduce_sparsity.main(argv) == 0  # every run is skipped the second time


def test_every_ablation_row_has_its_paper_table2_cell():
    """The paper column of the ablation table: a Table 2 value (or "-" where the paper has no such row)."""
    import reproduce_ablation as ablation
    for modality in ("d", "gd"):
        names = [name for name, _ in ablation.grid(modality, 18, 16)]
        assert set(names) == set(ablation.PAPER_TABLE2[modality])
    assert ablation.PAPER_TABLE2["d"]["loss_l1"].startswith("1170.58")  # ../shared/paper/tables.md, Table 2
    assert ablation.PAPER_TABLE2["gd"]["rgb"].startswith("859.53")


def test_convergence_rule_on_a_val_csv(tmp_path, capsys):
    import convergence
    assert convergence.spread([10.0, 5.0, 4.0, 4.1])[1] == pytest.approx(0.025)
    assert convergence.trend([10.0, 5.0, 4.0, 4.1]) == pytest.approx(8.1 / 15 - 1)
    assert convergence.trend([5.0, 4.0, 4.1]) is None  # no quarter before the last
    path = tmp_path / "val.csv"
    path.write_text("epoch,rmse\n0,3000\n1,2500\n2,2400\n3,2300\n4,2290\n5,2280\n6,2000\n7,2010\n")
    assert convergence.main([str(path)]) == 0
    assert "mean -12.3 % -> NOT converged" in capsys.readouterr().out  # 2005 against 2285: still falling
    path.write_text("epoch,rmse\n0,3000\n1,2500\n2,2100\n3,1900\n4,2100\n5,1900\n6,2150\n7,1850\n")
    convergence.main([str(path)])
    out = capsys.readouterr().out  # noisy (16 % spread) but flat: converged
    assert "mean +0.0 % -> converged" in out and "spread of the last quarter 16.2 %" in out
    with pytest.raises(SystemExit):
        convergence.main([str(tmp_path / "missing.csv")])


def _table3_runs(rmse_by_region: dict[str, dict[str, list[float]]]):
    """(jobs, runs) of reproduce_table3 with the given per-seed RMSE (mm) of each row in each region."""
    import reproduce_table3 as t3
    all_jobs = t3.jobs([0, 1])
    runs = {}
    for row, seed, name in all_jobs:
        index = 0 if seed == 0 else 1
        runs[name] = {"results": {region: {"rmse": values[row.key][index], "mae": 1.0, "irmse": 1.0, "imae": 1.0}
                                  for region, values in rmse_by_region.items()},
                      "convergence": {"converged": seed == 0}}
    return all_jobs, runs


def test_table3_findings_and_verdict_are_computed_from_the_numbers():
    import reproduce_table3 as t3
    gt = {"photo": [5000, 5200], "sparse+photo": [3500, 3700], "dense": [2500, 2700],
          "photo+scaffold": [3100], "sparse+scaffold": [0], "sparse+photo+scaffold": [2800], "dense+scaffold": [2000]}
    top = {**gt, "sparse+photo": [2000, 2200], "dense": [2400, 2600]}
    all_jobs, runs = _table3_runs({"gt": gt, "dense": gt, "top": top})
    baselines = {"results": {"ip_basic": {"gt": {"rmse": 3067}}, "nearest": {"gt": {"rmse": 3231}}}}
    a, b, c = t3.findings(all_jobs, runs, baselines)
    assert "mean RMSE supervised + scaffold, L1 2000 < supervised 2600 < self-supervised + scaffold 2800" in a
    assert "the paper's network: the paper's ordering (photo worst, supervised best) holds" in a
    assert "with the scaffold: the paper's ordering (photo worst, supervised best) holds" in a
    beaten = a.split("IP-Basic 3067 mm is beaten by ")[1].split(";")[0]
    assert "photometric only + scaffold" not in beaten and "supervised + scaffold" in beaten
    assert "the paper's network: the paper's ordering (photo worst, supervised best) does NOT hold" in c
    assert "self-supervised / supervised = 0.84 (on (a) 1.38): the gap shrinks" in c
    verdict = t3.verdict(all_jobs, runs)
    assert verdict.startswith("With the paper's network and loss trained to convergence (3 of 6 runs pass")
    assert "holds on the semi-dense GT, holds on the dense GT, full frame, does NOT hold on the dense GT, top" in verdict
    assert "the semi-dense GT under-rates self-supervision there, and self-supervision beats supervision" in verdict
    rows = {cells[0]: cells for cells in t3.rows_for("gt", all_jobs, runs, {"results": {k: {} for k in xu.BASELINES}},
                                                      True)}
    assert rows["photometric only"][1:4] == ["2", "5100 ± 100", "1 ± 0"] and rows["photometric only"][-1] == "1901"
    assert rows["supervised + scaffold, L1 (ours)"][1:3] == ["1", "2000"]


def test_table3_convergence_rule_and_steps_to_convergence(tmp_path):
    import reproduce_table3 as t3
    path = tmp_path / "val.csv"
    rmse = [9000, 5000, 4000, 3100, 3050, 3000, 3020, 3010]
    path.write_text("epoch,step,rmse\n" + "".join(f"{i},{50 * (i + 1)},{v}\n" for i, v in enumerate(rmse)))
    conv = t3.run_convergence(path, 0.03)
    assert conv["converged"] and conv["trend"] == pytest.approx(3015 / 3025 - 1)
    assert conv["tail_spread"] == pytest.approx(10 / 3010)  # the last 2 of 8
    # windows of 2: ..., (4000, 3100) 3550, (3100, 3050) 3075 (+2.0 % of 3015), ...: from the window ending at step 250
    assert conv["steps_to_converge"] == 250 and conv["steps"][-1] == 400
    path.write_text("epoch,step,rmse\n0,50,9000\n1,100,5000\n2,150,4000\n3,200,3000\n")
    conv = t3.run_convergence(path, 0.03)
    assert not conv["converged"] and conv["steps_to_converge"] is None and conv["trend"] == pytest.approx(-0.5)
    path.write_text("epoch,step,rmse\n0,50,9000\n1,100,5000\n")
    assert t3.run_convergence(path, 0.03)["trend"] is None


def test_table3_parts_run_every_run_once_and_every_row_has_both_recipes():
    import options
    import reproduce_table3 as t3
    all_jobs = t3.jobs([0, 1])
    names = [name for _, _, name in all_jobs]
    assert len(names) == len(set(names)) == 9  # 3 paper rows x 2 seeds + 3 scaffold rows
    parts = [[name for i, (_, _, name) in enumerate(all_jobs) if i % 2 == part] for part in (0, 1)]
    assert sorted(parts[0] + parts[1]) == sorted(names)
    assert t3.parse_part("1/2") == (1, 2)
    for bad in ("2/2", "1", "a/b", "-1/2"):
        with pytest.raises(ValueError):
            t3.parse_part(bad)
    shared = set()
    for row in t3.ROWS:
        cpu, paper = (vars(options.parse_args(["--config", str(t3.recipe_path(row, s))])) for s in ("cpu", "paper"))
        for args in (cpu, paper):  # the same training method at both scales
            assert (args["train_mode"], args["input"], args["scaffold"]) == \
                (paper["train_mode"], "rgbd", "none" if row.paper_network else "ipbasic")
            if "photo" in args["train_mode"]:
                assert (args["w_photo"], args["w_smooth"]) == (0.1, 0.1)  # the paper's weights
        assert (paper["layers"], paper["width"], paper["epochs"]) == (34, 64, 12)
        assert (cpu["layers"], cpu["width"]) == (18, 16)
        shared.add((cpu["epochs"], cpu["lr_step"], tuple(cpu["crop"]), cpu["max_val_samples"], cpu["batch_size"]))
    assert len(shared) == 1  # one budget for every row (recipe_value reads it from the first)


def test_runner_skips_finished_runs_and_re_evaluates_when_the_evaluation_changes(tiny_root, tmp_path):
    logged = []
    runner = xu.Runner(tmp_path, ["--data-folder", str(tiny_root)], log=logged.append)
    train = ["-m", "dense", "-i", "d", "-l", "18", "--width", "8", "--epochs", "1", "-b", "2", "--max-train-samples", "2",
             "--max-val-samples", "2", "--crop", "32", "64", "--no-tensorboard", "--no-progress", "-w", "0", "--cpu",
             "--threads", "1"]
    common = ["--max-val-samples", "2", "--no-progress", "-w", "0", "--cpu"]
    first = runner.train_and_evaluate("tiny", train, [*common, "--crop", "0", "0"], val="select")
    assert logged[0].startswith("[train] tiny") and first["eval_argv"][-6:-4] == ["0", "0"]
    whole = first["results"]["gt"]["n_images"]
    assert runner.train_and_evaluate("tiny", train, [*common, "--crop", "0", "0"], val="select") == first
    assert logged[-1].startswith("[skip] tiny")
    again = runner.train_and_evaluate("tiny", train, [*common, "--crop", "32", "64"], val="select")
    assert logged[-2].startswith("[re-evaluate] tiny") and not any(line.startswith("[train]") for line in logged[1:])
    assert again["wall_s"]["train"] == first["wall_s"]["train"] and again["train_argv"] == first["train_argv"]
    assert again["results"]["gt"]["n_images"] == whole and again["results"]["gt"]["rmse"] != first["results"]["gt"]["rmse"]
    faster = [*train[:-1], "2", "--pose-cache", str(tmp_path / "poses"), "--workers=1"]  # speed only: reused
    assert runner.train_and_evaluate("tiny", faster, [*common, "--crop", "32", "64"], val="select") == again
    assert logged[-1].startswith("[skip] tiny")
    other_seed = runner.train_and_evaluate("tiny", [*train, "--seed", "1"], [*common, "--crop", "32", "64"], val="select")
    assert logged[-3].startswith("[retrain] tiny") and logged[-2].startswith("[train] tiny")  # not the seed-0 numbers
    assert other_seed["train_argv"] != again["train_argv"] and "--seed" in other_seed["train_argv"]
    base = runner.baselines("fills", [*common, "--crop", "0", "0"], val="select")
    assert runner.baselines("fills", [*common, "--crop", "0", "0"], val="select") == base
    assert runner.baselines("fills", [*common, "--crop", "32", "64"], val="select")["argv"][-4:-2] == ["32", "64"]
    longer = runner.extend("tiny", 2, [*common, "--crop", "32", "64"], val="select")  # the run goes on: epoch 1
    assert logged[-2] == "[extend] tiny: to 2 epochs" and longer["n_epochs"] == 2
    assert longer["train_argv"] == other_seed["train_argv"] and longer["wall_s"]["train"] > other_seed["wall_s"]["train"]
    assert len((tmp_path / "runs" / "tiny" / "val.csv").read_text().splitlines()) == 1 + 2
    assert xu.read_json(tmp_path / "runs" / "tiny" / "result.json")["n_epochs"] == 2


def test_ablation_paper_column_follows_the_scale_rows():
    """At --scale paper the first row is the paper's own (ResNet-34, F1 = 32): its cell was ResNet-18's number."""
    import reproduce_ablation as ra
    assert ra.paper_column("paper")["d"]["base"].startswith("991.35")
    assert ra.paper_column("paper")["d"]["resnet18"].startswith("1003.78")
    assert ra.paper_column("paper")["d"]["width_half"].startswith("1015.20")
    assert ra.paper_column("cpu")["d"]["base"].startswith("1003.78")
    for scale in ("cpu", "paper"):  # every row of the grid has a cell
        layers, names = (18, ra.PAPER_TABLE2) if scale == "cpu" else (34, ra.PAPER_TABLE2_PAPER_SCALE)
        for modality in ("d", "gd"):
            rows = {name for name, _ in ra.grid(modality, layers, 32 if modality == "d" else 64)}
            assert rows <= set(ra.paper_column(scale)[modality]), (scale, modality, rows - set(names[modality]))


def test_result_argv_drops_only_the_options_of_speed_and_logging():
    import options
    argv = ["--data-folder", "D", "--threads", "1", "-w", "0", "--seed", "3", "--no-progress", "--pose-cache=P",
            "--projection-cache", "C", "-p", "5", "--lr", "2e-4", "--persistent-workers", "--amp", "bf16"]
    assert options.result_argv(argv) == ["--data-folder", "D", "--seed", "3", "--lr", "2e-4", "--amp", "bf16"]
    assert options.result_argv(["-w0", "-p5", "-b", "4", "-m", "dense"]) == ["-b", "4", "-m", "dense"]
    assert xu.same_run(argv, [*options.result_argv(argv), "--threads", "2"])
    assert not xu.same_run(argv, [*argv, "--epochs", "3"]) and not xu.same_run(None, argv)


def test_runner_resumes_with_todays_speed_options(tiny_root, tmp_path, monkeypatch):
    """An interrupted run started with --threads 1 and resumed by a command line with --threads 2 -w 0: the
    resume takes the new speed options (a resumed run otherwise takes the checkpoint's)."""
    import main
    logged, calls = [], []
    runner = xu.Runner(tmp_path, ["--data-folder", str(tiny_root)], log=logged.append)
    train = ["-m", "dense", "-i", "d", "-l", "18", "--width", "8", "--epochs", "1", "-b", "2", "--max-train-samples", "2",
             "--max-val-samples", "2", "--crop", "32", "64", "--no-tensorboard", "--no-progress", "--cpu"]
    argv = [*runner.data, *train, "--threads", "1", "--val", "select", "--result-dir", str(runner.runs_dir),
            "--run-name", "tiny"]
    xu.write_json(runner.runs_dir / ".tiny.train_argv.json", {"train_argv": argv})
    assert main.main(argv) == 0  # trained, but killed before its evaluation: no result.json
    original = main.main
    monkeypatch.setattr(main, "main", lambda a: calls.append(list(a)) or original(a))
    runner.train_and_evaluate("tiny", [*train, "--threads", "2", "-w", "0"], ["--max-val-samples", "2", "--cpu"],
                              val="select")
    assert any(line.startswith("[resume] tiny") for line in logged)
    assert calls[0][:2] == ["--resume", str(runner.runs_dir / "tiny" / "last.pth")]
    assert calls[0][-4:] == ["--threads", "2", "-w", "0"]
