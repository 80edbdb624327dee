"""Files and folders the toolkit writes get the user's usual permissions (0666 / 0777 less the umask).

Every writer goes through a temporary file (or folder) renamed into place; ``tempfile.mkstemp`` /
``mkdtemp`` would make them 0600 / 0700, so results, checkpoints and caches on a shared disk would be
unreadable by the user's group although their umask says otherwise.
"""
import os
import stat

import numpy as np
import pytest

import helper
import synthetic as sk
import synthetic.writer as writer
from dataloaders.pose_estimator import PoseCache, PoseResult
from dataloaders.pose_table import PoseTableWriter
from dataloaders.raw_loader import write_depth_png_atomic

UMASK = 0o027  # group may read, others nothing: neither 0600 nor 0644


@pytest.fixture
def umask():
    old = os.umask(UMASK)
    try:
        yield
    finally:
        os.umask(old)


def mode(path) -> int:
    return stat.S_IMODE(os.stat(path).st_mode)


def test_run_folder_files_follow_the_umask(tmp_path, umask):
    helper.save_checkpoint(tmp_path / "last.pth", {"step": 1})
    helper.atomic_write_text(tmp_path / "best.txt", "epoch 3\n")
    assert mode(tmp_path / "last.pth") == 0o640
    assert mode(tmp_path / "best.txt") == 0o640
    assert not list(tmp_path.glob(".*.tmp"))


def test_cache_files_follow_the_umask(tmp_path, umask):
    cache = PoseCache(tmp_path / "poses")
    key = PoseCache.make_key("drive", "image_02", 3, 4, "sift")
    cache.put(key, PoseResult(T=np.eye(4), success=True, n_matches=50, n_inliers=40, reason="ok"))
    (entry,) = (tmp_path / "poses").glob("*.json")
    assert mode(entry) == 0o640
    table = PoseTableWriter(tmp_path / "tables" / "drive.jsonl", {"version": 1})
    assert mode(table.path) == 0o640
    written = write_depth_png_atomic(tmp_path / "projected" / "0000000003.png", np.full((4, 6), 7.5, np.float32))
    assert written[0, 0] == 7.5 * 256
    assert mode(tmp_path / "projected" / "0000000003.png") == 0o640


def test_synthetic_dataset_folder_follows_the_umask(tmp_path, umask, monkeypatch):
    monkeypatch.setattr(writer, "generate_dataset", lambda folder, config, progress=False: None)
    folder = sk.ensure_synthetic_dataset(tmp_path / "cache")
    assert folder.is_dir() and (folder / writer.COMPLETE_MARKER).is_file()
    assert mode(folder) == 0o750
    assert not [p for p in (tmp_path / "cache").iterdir() if p.name.startswith(".")]


def test_images_and_intrinsics_are_fsynced_and_the_synthetic_set_syncs_once(tmp_path, monkeypatch):
    """The promise of docs/training.md ("What survives what") for run folders: temporary file, fsync, rename (the image writers skipped the
    fsync). The synthetic generator writes thousands of files without one (~7 ms each) and syncs once
    before its completion marker."""
    from dataloaders import depth_io
    from visualize import save_image
    calls = {"fsync": 0, "sync": 0}
    real_fsync = os.fsync
    monkeypatch.setattr(os, "fsync", lambda fd: (calls.__setitem__("fsync", calls["fsync"] + 1), real_fsync(fd)))
    monkeypatch.setattr(os, "sync", lambda: calls.__setitem__("sync", calls["sync"] + 1))
    save_image(tmp_path / "grid.png", np.zeros((4, 6, 3), np.uint8))
    depth_io.write_depth_png(tmp_path / "pred.png", np.ones((4, 6), np.float32))
    depth_io.write_intrinsics_txt(tmp_path / "K.txt", np.eye(3))
    assert calls == {"fsync": 3, "sync": 0}
    depth_io.write_depth_png(tmp_path / "cache.png", np.ones((4, 6), np.float32), durable=False)
    assert calls["fsync"] == 3 and depth_io.read_depth_png(tmp_path / "cache.png").max() == 1.0
    root = sk.ensure_synthetic_dataset(tmp_path / "cache", sk.SyntheticConfig(
        n_drives=2, n_frames=12, height=32, width=96, workers=1))
    assert (root / sk.COMPLETE_MARKER).is_file()
    assert calls["sync"] == 1 and calls["fsync"] <= 3 + 5  # the set's few JSON files, not its images
