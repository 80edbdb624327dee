"""scripts/gpu_check.sh (benchmarks/gpu_check.py): its CPU dry run goes through every step of the GPU check
(data generated locally, pose tables, network cases, sparse+photo training) and writes one JSON and one
Markdown file; bad input is a one-line error (rc 2). No timing is asserted."""
import json
import math
import subprocess
from pathlib import Path

import pytest
import torch

from benchmarks import gpu_check

REPO_ROOT = Path(__file__).resolve().parents[1]
SCRIPT = REPO_ROOT / "scripts" / "gpu_check.sh"


def run_check(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", str(SCRIPT), *args], capture_output=True, text=True, timeout=timeout, cwd=REPO_ROOT)


def test_dry_run_writes_one_json_and_one_markdown(tmp_path):
    out = tmp_path / "report"
    done = run_check(str(out), "--dry-run", "--work-dir", str(tmp_path))
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-2000:]
    assert sorted(p.name for p in out.iterdir()) == ["gpu_check.json", "gpu_check.md"]
    assert not [p for p in tmp_path.iterdir() if p.name.startswith("gpu_check_")]  # scratch removed
    summary = json.loads((out / "gpu_check.json").read_text())
    assert summary["dry_run"] and summary["all_ok"] and summary["config"]["device"] == "cpu"
    steps = summary["steps"]
    assert [name for name, step in steps.items() if step["status"] == "ok"] == \
        ["data", "poses", "network", "train", "trainer", "trainer_resume"]
    assert steps["torchrun"]["status"] == "skipped"  # no two GPUs
    trainer = steps["trainer"]["figures"]  # the real main.py: trained, checkpointed, resumed, validated twice
    assert [row["epoch"] for row in trainer["epochs"]] == ["0", "1"] and len(trainer["validations"]) == 2
    assert {"last.pth", "best.pth"} <= set(trainer["checkpoints"])
    assert steps["compile_infer"]["status"] == steps["compile_train"]["status"] == "skipped"
    for mode in ("infer", "train"):
        rows = summary["network"][mode]
        assert list(rows) == ["fp32", "amp_bf16", "channels_last", "channels_last+amp_bf16"]
        assert all(row["samples_per_s"] > 0 and row["peak_mem_mib"] > 0 for row in rows.values())
    train = summary["train_run"]
    assert train["train_mode"] == "sparse+photo" and train["pose_tables"] and train["steps"] >= 2
    assert math.isfinite(train["data_per_step"]["median_s"]) and train["compute_per_step"]["median_s"] > 0
    assert summary["poses"]["pairs"] > 0 and summary["poses"]["missing"] == 0
    assert summary["peak_memory_mib"] > 0
    text = (out / "gpu_check.md").read_text()
    for heading in ("# GPU check (dry run on the CPU)", "## Network", "## sparse+photo training run", "## Steps",
                    "## main.py: sparse+photo with the IP-Basic scaffold"):
        assert heading in text
    assert "| channels_last+amp_bf16 |" in text and "data per step" in text


@pytest.mark.parametrize("args, message", [
    ((), "give the output folder"),
    (("out", "--dry-run", "--budget-s", "0"), "--budget-s must be > 0"),
    (("out", "--warp-drive"), "unrecognized arguments"),
])
def test_bad_input_is_one_line_rc2(tmp_path, args, message):
    done = run_check(*[str(tmp_path / a) if a == "out" else a for a in args], timeout=60)
    assert done.returncode == 2 and message in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1 and not done.stdout


@pytest.mark.skipif(torch.cuda.is_available(), reason="on a CUDA machine this would start the real check")
def test_without_cuda_the_real_check_refuses_in_one_line(tmp_path):
    done = run_check(str(tmp_path / "out"), timeout=60)
    expected = "is a CPU build: install the CUDA build" if torch.version.cuda is None else "CUDA is not available"
    assert done.returncode == 2 and expected in done.stderr
    assert len(done.stderr.strip().splitlines()) == 1


def test_the_environment_is_checked_first_one_line_per_missing_module(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(gpu_check, "REQUIRED_MODULES", ("torch", "no_such_module_a", "no_such_module_b"))
    assert gpu_check.main([str(tmp_path / "out"), "--dry-run"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"gpu_check.sh: error: Python module {name} is missing: pip install -r requirements.txt"
                   for name in ("no_such_module_a", "no_such_module_b")]
    assert not (tmp_path / "out").exists()


def test_the_step_caps_fit_the_default_budget():
    caps = gpu_check.STEP_CAPS_S
    total = caps["data"] + caps["poses"] + caps["network"] + 60 + caps["train_extra"] + caps["trainer"]
    assert total + gpu_check.REPORT_RESERVE_S <= 480  # torchrun (two GPUs) and compile take what is left


def test_report_of_a_timed_out_compile_and_a_failed_step():
    steps = {"data": {"status": "ok", "wall_s": 1.0}, "poses": {"status": "ok", "wall_s": 1.0},
             "network": {"status": "ok", "wall_s": 1.0},
             "train": {"status": "failed", "wall_s": 2.0, "limit_s": 60, "log_tail": ["Traceback", "boom"]},
             "compile_infer": {"status": "timeout", "wall_s": 9.0, "limit_s": 9, "log_tail": ["compiling"]},
             "compile_train": {"status": "skipped", "reason": "no time left", "wall_s": 0.0}}
    assert not gpu_check.all_ok(steps)
    assert gpu_check.all_ok({**steps, "train": {"status": "ok"}, "compile_infer": {"status": "skipped"}})
    network = {"levers": {"infer": {"fp32": {"median_s": 0.5, "samples_per_s": 16.0, "speedup": 1.0, "peak_mem_mib": 9e3}},
                          "train": {}}}
    compiled = {"levers": {"infer": {"fp32": {"median_s": 0.6, "samples_per_s": 13.3},
                                     gpu_check.COMPILE_LEVER: {"median_s": 0.1, "samples_per_s": 80.0,
                                                               "first_iter_s": 50.0, "peak_mem_mib": 7e3}}}}
    rows = gpu_check.network_rows({"network": network, "compile_infer": compiled})
    assert rows["infer"][gpu_check.COMPILE_LEVER]["speedup"] == pytest.approx(5.0)  # vs the network step's fp32
    assert "fp32 (compile step)" in rows["infer"]
    summary = {"config": {"device": "cuda", "layers": 34, "height": 352, "width": 1216, "batch_size": 8,
                          "train_amp": "bf16"},
               "environment": {"gpu": "GPU", "cpus": 16, "torch": "2", "cuda": "12", "load_avg_1_5_15min": [0, 0, 0]},
               "dry_run": False, "total_s": 400.0, "budget_s": 480.0, "all_ok": False, "peak_memory_mib": 9e3,
               "network": rows, "train_run": None, "poses": None, "steps": steps}
    text = gpu_check.markdown(summary)
    assert "all steps ok: NO" in text and "### train: failed" in text and "boom" in text
    assert "### compile_infer: timeout" in text and "no time left" in text
    assert "infer 50.0 s" in text and "| 80.00 | 5.00x |" in text
