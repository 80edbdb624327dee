"""Shared plumbing of the benchmark: machine description, timing, peak memory, backend flags.

Owns what every section uses: the worker result-line prefix and dtype tables, ``machine_info``
(CPU model and flags, threads, torch build, GPU, load average), ``synchronize`` and
``time_iterations`` (per-call wall and CPU seconds of a step, median of the timed calls),
``PeakMemory`` (VmHWM on the CPU, ``max_memory_allocated`` on CUDA) and the per-case backend
settings (``apply_backend_flags``, ``autocast_context``).
"""
from __future__ import annotations

import contextlib
import os
import platform
import resource
import statistics
import sys
import time
from pathlib import Path
from typing import Any, Callable

import torch

RESULT_PREFIX = "BENCHMARK_RESULT "
AMP_DTYPES = {"bf16": torch.bfloat16, "fp16": torch.float16}
CPU_FLAGS = ("avx2", "fma", "avx512f", "avx512_bf16", "avx512_vnni", "amx_tile", "amx_bf16", "amx_int8")
MIB = 2.0 ** 20


# ============================================================================ machine

def cpu_model_and_flags() -> tuple[str, set[str]]:
    """CPU model name and its /proc/cpuinfo flags (empty set where unavailable)."""
    model, flags = platform.processor() or platform.machine(), set()
    try:
        text = Path("/proc/cpuinfo").read_text()
    except OSError:
        return model, flags
    for line in text.splitlines():
        key, _, value = line.partition(":")
        if key.strip() == "model name":
            model = value.strip()
        elif key.strip() == "flags":
            flags = set(value.split())
            break
    return model, flags


def machine_info(device: str) -> dict[str, Any]:
    """What the figures were measured on (CPU, flags, threads, torch build, GPU, load average)."""
    model, flags = cpu_model_and_flags()
    info = {"cpu": model, "n_cpus": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "cpu_flags": {flag: flag in flags for flag in CPU_FLAGS},
            "torch": torch.__version__, "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "mkldnn_available": torch.backends.mkldnn.is_available(), "device": device,
            "load_avg_1_5_15min_start": list(os.getloadavg())}
    if device == "cuda":
        props = torch.cuda.get_device_properties(0)
        info.update(gpu=props.name, gpu_memory_gib=props.total_memory / 2 ** 30,
                    cuda=torch.version.cuda, cudnn=torch.backends.cudnn.version(),
                    cudnn_allow_tf32=torch.backends.cudnn.allow_tf32,
                    matmul_allow_tf32=torch.backends.cuda.matmul.allow_tf32)
    return info


def synchronize(device: str) -> None:
    if device == "cuda":
        torch.cuda.synchronize()


# ============================================================================ memory

def _proc_status_kib(field: str) -> float | None:
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return float(line.split()[1])
    except OSError:
        pass
    return None


def reset_peak_rss() -> bool:
    """Reset this process's peak RSS (Linux: write 5 to /proc/self/clear_refs); False if impossible."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def peak_rss_mib() -> float:
    """Peak resident set size of this process, MiB (VmHWM, else ru_maxrss)."""
    hwm = _proc_status_kib("VmHWM")
    if hwm is not None:
        return hwm / 1024.0
    maxrss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return maxrss / MIB if sys.platform == "darwin" else maxrss / 1024.0  # bytes on macOS, KiB elsewhere


def current_rss_mib() -> float:
    rss = _proc_status_kib("VmRSS")
    return peak_rss_mib() if rss is None else rss / 1024.0


class PeakMemory:
    """Peak memory over a block: max_memory_allocated on CUDA, peak RSS (VmHWM) on the CPU.

    ``start()`` records the baseline (RSS of the process / allocated CUDA memory) and resets the peak;
    ``result()`` returns {"peak_mem_mib", "base_mem_mib", "mem_kind", "peak_reset"}.
    """

    def __init__(self, device: str):
        self.device = device
        self.base = 0.0
        self.reset_ok = True

    def start(self) -> None:
        if self.device == "cuda":
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            self.base = torch.cuda.memory_allocated() / MIB
        else:
            self.base = current_rss_mib()
            self.reset_ok = reset_peak_rss()

    def result(self) -> dict[str, Any]:
        if self.device == "cuda":
            torch.cuda.synchronize()
            return {"peak_mem_mib": torch.cuda.max_memory_allocated() / MIB, "base_mem_mib": self.base,
                    "mem_kind": "cuda_max_allocated", "peak_reset": True}
        return {"peak_mem_mib": peak_rss_mib(), "base_mem_mib": self.base, "mem_kind": "rss_hwm",
                "peak_reset": self.reset_ok}


# ============================================================================ backend settings of a case

def apply_backend_flags(spec: dict[str, Any]) -> None:
    """Threads, oneDNN and cuDNN settings of a case (process-wide: one case per process)."""
    if spec.get("threads"):
        torch.set_num_threads(int(spec["threads"]))
    torch.backends.mkldnn.enabled = bool(spec.get("mkldnn", True))
    if spec["device"] == "cuda":
        torch.backends.cudnn.benchmark = bool(spec.get("cudnn_benchmark", False))


def autocast_context(device: str, amp: str | None) -> contextlib.AbstractContextManager:
    """bf16/fp16 autocast on ``device``, or a no-op context when ``amp`` is None."""
    if amp is None:
        return contextlib.nullcontext()
    return torch.autocast(device_type=device, dtype=AMP_DTYPES[amp])


# ============================================================================ timing

def time_iterations(step: Callable[[], Any], n_iters: int, n_warmup: int, device: str) -> dict[str, Any]:
    """Seconds of each call of ``step`` (synchronised on CUDA): the first call (includes compile /
    cuDNN autotuning), the median and min of the ``n_iters`` timed ones after ``n_warmup`` calls, and
    the median CPU seconds of this process per call (all threads; on a shared machine it shows how
    much of the cores the case actually got)."""
    def timed() -> tuple[float, float]:
        synchronize(device)
        start, cpu_start = time.perf_counter(), time.process_time()
        step()
        synchronize(device)
        return time.perf_counter() - start, time.process_time() - cpu_start

    warm = [timed()[0] for _ in range(n_warmup)]
    times, cpu_times = zip(*(timed() for _ in range(n_iters)))
    return {"median_s": statistics.median(times), "min_s": min(times), "times_s": list(times),
            "cpu_median_s": statistics.median(cpu_times), "first_iter_s": warm[0] if warm else times[0]}
