"""Tests of predict.py (``main.py --predict``): the checkpoint line (file, SHA-256, network), the mask of the
rows the LiDAR covers (``<stem>_valid.png``, ``--zero-above-lidar``) and the classical fills without a
checkpoint (``--method nearest|ip_basic``). Inputs are 24 x 40 frames; networks ResNet-18 at width 8.

(The end-to-end train -> predict path and the older --predict errors are in test_main.py.)
"""
from __future__ import annotations

import hashlib
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

import evaluate
import helper
import main
import options
import predict
import visualize
from dataloaders.depth_io import depth_to_uint16, read_depth_png, write_depth_png, write_rgb
from model import DepthCompletionNet
from scaffold import keep_lidar_depths

pytestmark = pytest.mark.usefixtures("one_thread")

TOP_ROW = 7  # the topmost LiDAR row of the test frame


def lidar_frame(top: int = TOP_ROW) -> np.ndarray:
    """24 x 40 sparse depth (metres): points every 3rd row from ``top`` down, every 4th column, 8-20 m."""
    sparse = np.zeros((24, 40), np.float32)
    rows = np.arange(top, 24, 3)
    sparse[top::3, ::4] = (8.0 + rows[:, None] * 0.5 + np.arange(0, 40, 4)[None] * 0.05).astype(np.float32)
    return sparse


def save_net(path: Path, modality: str = "d", **kwargs) -> Path:
    torch.manual_seed(0)
    net = DepthCompletionNet(modality, 18, width=8, init_std=0.1, **kwargs)
    helper.save_checkpoint(path, {"model": net.state_dict(), "model_config": net.to_config()})
    return path


def read_mask(path: Path) -> np.ndarray:
    mask = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert mask is not None and mask.dtype == np.uint8 and mask.ndim == 2, path
    return mask


@pytest.fixture
def frame(tmp_path):
    """(sparse file, rgb file of the same stem, K file) of one 24 x 40 frame."""
    write_depth_png(tmp_path / "a.png", lidar_frame())
    (tmp_path / "rgb").mkdir()
    write_rgb(tmp_path / "rgb" / "a.png", np.tile(np.array([10, 200, 30], np.uint8), (24, 40, 1)))
    (tmp_path / "K.txt").write_text("30 0 20 0 30 12 0 0 1\n")
    return tmp_path / "a.png", tmp_path / "rgb" / "a.png", tmp_path / "K.txt"


# ============================================================================ 1. the checkpoint line

def test_predict_prints_the_checkpoint_its_sha256_and_network(tmp_path, frame, capsys):
    sparse, _, _ = frame
    ckpt = save_net(tmp_path / "net.pth", scaffold="ipbasic")
    assert main.main(["--predict", str(ckpt), "--sparse", str(sparse), "--out", str(tmp_path / "out"), "--cpu"]) == 0
    lines = [line for line in capsys.readouterr().out.splitlines() if line.startswith("checkpoint:")]
    sha = hashlib.sha256(ckpt.read_bytes()).hexdigest()[:12]
    assert lines == [f"checkpoint: {ckpt} (sha256 {sha}), ResNet-18, input d, width 8, scaffold ipbasic/residual"]

    # the bare --predict names the shipped file, its hash and the epoch its metrics come from
    assert main.main(["--predict", "--sparse", str(sparse), "--out", str(tmp_path / "out2"), "--cpu"]) == 0
    shipped = options.SHIPPED_CHECKPOINT
    line, = [line for line in capsys.readouterr().out.splitlines() if line.startswith("checkpoint:")]
    assert line.startswith(f"checkpoint: {shipped} (sha256 {hashlib.sha256(shipped.read_bytes()).hexdigest()[:12]}), "
                           "ResNet-18, input d, width 16, scaffold ipbasic/select, epoch ")


def test_file_sha256_reads_in_blocks(tmp_path):
    data = np.random.default_rng(0).bytes(3 * (1 << 20) + 17)  # more than one 1 MiB block
    (tmp_path / "f").write_bytes(data)
    assert predict.file_sha256(tmp_path / "f") == hashlib.sha256(data).hexdigest()


# ============================================================================ 2. the rows above the LiDAR

def test_lidar_rows_is_every_row_from_the_topmost_point_down():
    sparse = np.zeros((6, 5), np.float32)
    assert not predict.lidar_rows(sparse).any()  # no point: nothing is measured
    sparse[3, 4] = 7.0
    sparse[5, 0] = 9.0
    valid = predict.lidar_rows(sparse)
    assert valid.dtype == bool and valid.shape == (6, 5)
    assert not valid[:3].any() and valid[3:].all()  # whole rows, including row 4 without a point
    sparse[0, 2] = 1.0
    assert predict.lidar_rows(sparse).all()


def test_predict_writes_the_valid_mask_and_zero_above_lidar_blanks_those_rows(tmp_path, frame, capsys):
    sparse, _, K = frame
    ckpt = save_net(tmp_path / "net.pth")
    base = ["--predict", str(ckpt), "--sparse", str(sparse), "--intrinsics", str(K), "--ply", "ascii", "--cpu"]
    assert main.main(base + ["--out", str(tmp_path / "plain")]) == 0
    mask = read_mask(tmp_path / "plain" / "a_valid.png")
    assert mask.shape == (24, 40) and set(np.unique(mask)) == {0, 255}
    assert (mask[:TOP_ROW] == 0).all() and (mask[TOP_ROW:] == 255).all()
    assert f"a_valid.png ({100 * TOP_ROW / 24:.1f} % above the LiDAR)" in capsys.readouterr().out
    plain = read_depth_png(tmp_path / "plain" / "a_depth.png")
    assert (plain[:TOP_ROW] > 0).all()  # the network extrapolates there (tau: never 0)

    assert main.main(base + ["--out", str(tmp_path / "zeroed"), "--zero-above-lidar"]) == 0
    zeroed = read_depth_png(tmp_path / "zeroed" / "a_depth.png")
    assert (zeroed[:TOP_ROW] == 0).all()  # KITTI's "no depth"
    np.testing.assert_array_equal(zeroed[TOP_ROW:], plain[TOP_ROW:])
    np.testing.assert_array_equal(read_mask(tmp_path / "zeroed" / "a_valid.png"), mask)
    assert visualize.read_ply_vertex_count(tmp_path / "plain" / "a.ply") == 24 * 40
    assert visualize.read_ply_vertex_count(tmp_path / "zeroed" / "a.ply") == (24 - TOP_ROW) * 40
    colour = cv2.imread(str(tmp_path / "zeroed" / "a_depth_color.png"))
    assert (colour[:TOP_ROW] == 0).all() and colour[TOP_ROW:].any()  # missing depth is black


def test_zero_above_lidar_needs_predict_and_a_sparse_input(tmp_path, frame, capsys):
    _, rgb, _ = frame
    with pytest.raises(SystemExit) as exit_info:
        options.parse_args(["--zero-above-lidar"])
    assert exit_info.value.code == 2 and "--zero-above-lidar is only used with --predict" in capsys.readouterr().err
    ckpt = save_net(tmp_path / "rgb.pth", modality="rgb")
    assert main.main(["--predict", str(ckpt), "--rgb", str(rgb), "--out", str(tmp_path / "out"), "--cpu",
                      "--zero-above-lidar"]) == 2
    err = capsys.readouterr().err
    assert "--zero-above-lidar" in err and "give --sparse" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out").exists()
    # an image-only network without --sparse: no LiDAR, so no mask
    assert main.main(["--predict", str(ckpt), "--rgb", str(rgb), "--out", str(tmp_path / "out"), "--cpu"]) == 0
    assert (tmp_path / "out" / "a_depth.png").is_file() and not (tmp_path / "out" / "a_valid.png").exists()


# ============================================================================ 3. classical fills

@pytest.mark.parametrize("method", ["nearest", "ip_basic", "scan_lines"])
def test_predict_method_writes_the_baseline_fill_without_a_checkpoint(method, tmp_path, frame, capsys):
    sparse, rgb, K = frame
    out = tmp_path / "out"
    assert main.main(["--predict", "--method", method, "--sparse", str(sparse), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert f"method: {method} (" in printed and "checkpoint:" not in printed
    d = torch.from_numpy(read_depth_png(sparse))[None, None]
    expected = evaluate.baseline_fill({"d": d}, method)[0, 0].numpy()  # what --evaluate --baselines scores
    np.testing.assert_array_equal(cv2.imread(str(out / "a_depth.png"), cv2.IMREAD_UNCHANGED), depth_to_uint16(expected))
    assert (expected[:TOP_ROW] > 0).all()  # both fills extend to the top: the mask says so
    assert (read_mask(out / "a_valid.png")[:TOP_ROW] == 0).all()
    assert (out / "a_depth_color.png").is_file() and not (out / "a.ply").exists()

    # --rgb colours the point cloud; --keep-lidar and --zero-above-lidar as with a network
    assert main.main(["--predict", "--method", method, "--sparse", str(sparse), "--rgb", str(rgb.parent),
                      "--intrinsics", str(K), "--ply", "ascii", "--keep-lidar", "--zero-above-lidar",
                      "--out", str(tmp_path / "ply")]) == 0
    kept = keep_lidar_depths(evaluate.baseline_fill({"d": d}, method), d)[0, 0].numpy()
    kept[:TOP_ROW] = 0
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "ply" / "a_depth.png"), cv2.IMREAD_UNCHANGED),
                                  depth_to_uint16(kept))
    lines = (tmp_path / "ply" / "a.ply").read_text().splitlines()
    body = lines[lines.index("end_header") + 1:]
    assert len(body) == (24 - TOP_ROW) * 40 and all(line.split()[3:] == ["10", "200", "30"] for line in body)


def test_predict_method_refuses_a_checkpoint_and_network_options(tmp_path, frame, capsys):
    sparse, rgb, _ = frame
    ckpt = save_net(tmp_path / "net.pth")
    out = tmp_path / "out"
    for argv, message in (
            (["--predict", str(ckpt), "--method", "nearest", "--sparse", str(sparse), "--out", str(out)],
             f"--method nearest fills the LiDAR without a network: give --predict without CKPT (got {ckpt})"),
            (["--predict", str(options.SHIPPED_CHECKPOINT), "--method", "ip_basic", "--sparse", str(sparse),
              "--out", str(out)], "--method ip_basic fills the LiDAR without a network"),  # named, even the shipped
            (["--method", "ip_basic"], "--method ip_basic is only used with --predict")):
        with pytest.raises(SystemExit) as exit_info:
            main.main(argv)
        assert exit_info.value.code == 2 and message in capsys.readouterr().err, argv
    assert options.parse_args(["--predict", str(ckpt), "--method", "network", "--out", "o"]).predict == ckpt
    for extra, message in ((["-l", "18", "--amp", "bf16"], "--amp, --layers: not used by --predict --method nearest"),
                           (["--scaffold", "ipbasic"], "--scaffold: not used by --predict --method nearest")):
        assert main.main(["--predict", "--method", "nearest", "--sparse", str(sparse), "--out", str(out)] + extra) == 2
        err = capsys.readouterr().err
        assert message in err and len(err.strip().splitlines()) == 1, extra
    assert main.main(["--predict", "--method", "nearest", "--rgb", str(rgb), "--out", str(out)]) == 2
    assert "--method nearest fills the LiDAR: give --sparse" in capsys.readouterr().err
    assert not out.exists()


def test_predict_takes_a_recipe_and_refuses_its_unused_keys(tmp_path, frame, capsys):
    """--config itself is no ignored option; the recipe's keys are checked as typed ones are."""
    sparse, _, _ = frame
    (tmp_path / "keep.toml").write_text("keep-lidar = true\n")
    (tmp_path / "lr.toml").write_text("lr = 0.1\n")
    base = ["--predict", "--method", "nearest", "--sparse", str(sparse), "--cpu"]
    assert main.main(base + ["--config", str(tmp_path / "keep.toml"), "--out", str(tmp_path / "a")]) == 0
    assert main.main(base + ["--config", str(tmp_path / "lr.toml"), "--out", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err
    assert "--lr: not used by --predict" in err and "--config" not in err
