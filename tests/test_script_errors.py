"""The command-line scripts refuse bad input in one line with exit code 2 (no traceback), before any work."""
from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "scripts"))


def _one_line(capsys, script: str) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert err and err[-1].startswith(f"{script}: error:") and not any("Traceback" in line for line in err), err
    return err[-1]


@pytest.mark.parametrize("argv, message", [
    (["--drives", "1"], "n_drives must be >= 2"),
    (["--frames", "5"], "n_frames must be >= 12"),
    (["--workers", "0"], "workers must be >= 1"),
    (["--moving-cars", "-1"], "moving_cars must be >= 0"),
])
def test_make_synthetic_kitti(argv, message, tmp_path, capsys):
    import make_synthetic_kitti
    assert make_synthetic_kitti.main(["--out", str(tmp_path / "out"), *argv]) == 2
    assert message in _one_line(capsys, "make_synthetic_kitti.py") and not (tmp_path / "out").exists()
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    assert make_synthetic_kitti.main(["--out", str(a_file)]) == 2
    assert "is a file" in _one_line(capsys, "make_synthetic_kitti.py")


def test_show_sample_and_evaluate_pose(tmp_path, capsys):
    import evaluate_pose
    import show_sample
    assert show_sample.main(["--data-folder", str(tmp_path / "nope"), "--out", str(tmp_path / "x.png")]) == 2
    assert "not found" in _one_line(capsys, "show_sample.py")
    assert show_sample.main(["--data-folder", str(tmp_path), "--max-depth", "0", "--out", str(tmp_path / "x.png")]) == 2
    assert "--max-depth must be > 0" in _one_line(capsys, "show_sample.py")
    assert evaluate_pose.main(["--data-folder", str(tmp_path / "nope")]) == 2
    assert "no such folder" in _one_line(capsys, "evaluate_pose.py")
    assert evaluate_pose.main(["--data-folder", str(tmp_path), "--max-pairs", "0"]) == 2
    assert "--max-pairs must be >= 1" in _one_line(capsys, "evaluate_pose.py")


def test_convergence_on_a_file_that_is_not_a_val_csv(tmp_path, capsys):
    import convergence
    for name, content in (("words.csv", b"epoch,rmse\n0,abc\n1,2\n"), ("zeros.csv", b"epoch,rmse\n0,0\n1,0\n"),
                          ("binary.csv", bytes(range(256)))):
        (tmp_path / name).write_bytes(content)
        with pytest.raises(SystemExit) as exit_info:
            convergence.main([str(tmp_path / name)])
        assert exit_info.value.code == 2
        assert str(tmp_path / name) in _one_line(capsys, "convergence.py")


def test_link_udacity_raw_without_arguments_prints_its_usage(tmp_path):
    done = subprocess.run(["bash", str(REPO / "scripts" / "link_udacity_raw.sh")], capture_output=True, text=True)
    assert done.returncode == 2 and done.stderr.startswith("usage: bash scripts/link_udacity_raw.sh")
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    done = subprocess.run(["bash", str(REPO / "scripts" / "link_udacity_raw.sh"), str(tmp_path), str(a_file)],
                          capture_output=True, text=True)
    assert done.returncode == 2 and "is a file" in done.stderr


def test_output_paths_are_checked_before_the_work(tmp_path, capsys):
    """An output that is a folder, or under a file, stops the scripts at once (they used to fail after the
    benchmark, the poses, the windows or the training runs, losing the results)."""
    import benchmark
    import export_checkpoint
    import precompute_poses
    import reproduce_table3
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    shipped = str(REPO / "checkpoints" / "real_kitti_rgbd_ipbasic.pth")
    for module, argv, message in ((benchmark, ["--json-out", str(tmp_path)], "is a folder"),
                                  (precompute_poses, ["--json-out", str(tmp_path)], "is a folder"),
                                  (export_checkpoint, [shipped, str(tmp_path)], "is a folder"),
                                  (reproduce_table3, ["--out", str(a_file)], "cannot write in")):
        with pytest.raises(SystemExit) as exit_info:
            module.main(argv)
        assert exit_info.value.code == 2, module.__name__
        assert message in capsys.readouterr().err, module.__name__
    assert a_file.read_text() == "x"
