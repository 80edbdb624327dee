"""Runs the timed cases, each in a fresh ``scripts/benchmark.py --worker-spec`` process (default)
or inline, memoised by spec so that sections share their baselines.

Owns ``WORKERS`` (case kind -> worker function), ``run_worker`` (errors become {"error": ...}),
``run_isolated`` (one case per subprocess; its result is the ``RESULT_PREFIX`` line) and
``CaseRunner``.
"""
from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any, Callable

from benchmarks.common import RESULT_PREFIX
from benchmarks.network import run_amp_accuracy, run_model_case
from benchmarks.train import run_train_seconds

# the CLI, which runs one case when given --worker-spec
SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "benchmark.py"

WORKERS = {"model": run_model_case, "amp_accuracy": run_amp_accuracy, "train_run": run_train_seconds}


def run_worker(spec: dict[str, Any]) -> dict[str, Any]:
    """Run one case in this process; errors become {"error": ...} so one failing lever
    (e.g. torch.compile without a compiler) does not end the benchmark."""
    try:
        return WORKERS[spec["kind"]](spec)
    except Exception as exc:  # noqa: BLE001 - reported in the table/JSON, not swallowed
        return {"error": f"{type(exc).__name__}: {exc}"}


def run_isolated(spec: dict[str, Any], timeout_s: float | None) -> dict[str, Any]:
    """Run one case in a fresh Python process (scripts/benchmark.py with --worker-spec)."""
    command = [sys.executable, str(SCRIPT), "--worker-spec", json.dumps(spec)]
    try:
        done = subprocess.run(command, capture_output=True, text=True, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return {"error": f"timed out after {timeout_s:g} s"}
    lines = [line for line in done.stdout.splitlines() if line.startswith(RESULT_PREFIX)]
    if done.returncode != 0 or not lines:
        tail = (done.stderr or done.stdout).strip().splitlines()[-5:]
        return {"error": f"worker exited with {done.returncode}: " + " | ".join(tail)}
    return json.loads(lines[-1][len(RESULT_PREFIX):])


class CaseRunner:
    """Runs cases (isolated or inline), memoised by spec so sections share their baselines."""

    def __init__(self, isolate: bool, timeout_s: float | None, log: Callable[[str], None]):
        self.isolate = isolate
        self.timeout_s = timeout_s
        self.log = log
        self._done: dict[str, dict[str, Any]] = {}

    def __call__(self, spec: dict[str, Any], label: str) -> dict[str, Any]:
        key = json.dumps(spec, sort_keys=True)
        if key not in self._done:
            self.log(f"  running {label} ...")
            start = time.perf_counter()
            result = run_isolated(spec, self.timeout_s) if self.isolate else run_worker(spec)
            result["wall_s"] = time.perf_counter() - start
            if "error" in result:
                self.log(f"    {label}: {result['error']}")
            self._done[key] = result
        return dict(self._done[key])
