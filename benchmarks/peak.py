"""GEMM peak of the machine: the FLOP/s ceiling the model and levers sections compare with.

Owns ``measure_gemm_peak`` (an n x n x n matmul, n grown until one product is long enough),
``measure_peak`` / ``measure_peaks`` (per compute dtype: fp32, bf16; tf32 and fp16 on CUDA) and
``compute_dtype_key`` (the peak a case is compared with: the dtype its convolutions run in).
"""
from __future__ import annotations

import contextlib
import statistics
import time
from typing import Any, Iterator

import torch

from benchmarks.common import synchronize

PEAK_DTYPES = {"fp32": torch.float32, "tf32": torch.float32, "bf16": torch.bfloat16, "fp16": torch.float16}


def _time_matmul(a: torch.Tensor, b: torch.Tensor, n_calls: int, device: str) -> tuple[float, float]:
    """(wall seconds, CPU seconds of this process, all threads) per ``a @ b``, averaged over
    ``n_calls`` back-to-back products."""
    synchronize(device)
    start, cpu_start = time.perf_counter(), time.process_time()
    for _ in range(n_calls):
        torch.mm(a, b)
    synchronize(device)
    return (time.perf_counter() - start) / n_calls, (time.process_time() - cpu_start) / n_calls


def measure_gemm_peak(dtype: torch.dtype, device: str, size: int | None = None, n_repeat: int = 5,
                      min_time_s: float = 0.2) -> dict[str, Any]:
    """Measured GEMM throughput of an n x n x n matmul (2 n^3 FLOP), median over ``n_repeat``.

    ``size`` None grows n from 256 (doubling) until one product takes >= ``min_time_s`` or n reaches
    4096 (CPU) / 8192 (CUDA), so a slow dtype (bf16 without AMX/AVX512-BF16) stays affordable.
    Returns {"flops_per_s" (median, wall clock), "max_flops_per_s", "flops_per_cpu_s" (FLOP per
    CPU-second of this process: what the cores it actually got delivered), "n", "dtype"}.
    """
    max_size = 8192 if device == "cuda" else 4096
    n_calls = 10 if device == "cuda" else 1
    n = size or 256
    generator = torch.Generator().manual_seed(0)
    while True:
        a = torch.randn(n, n, generator=generator).to(device=device, dtype=dtype)
        b = torch.randn(n, n, generator=generator).to(device=device, dtype=dtype)
        seconds, _ = _time_matmul(a, b, n_calls, device)  # also the warm-up of this size
        if size is not None or seconds * n_calls >= min_time_s or n >= max_size:
            break
        n *= 2
    walls, cpus = zip(*(_time_matmul(a, b, n_calls, device) for _ in range(n_repeat)))
    flops = 2.0 * n ** 3
    return {"flops_per_s": flops / statistics.median(walls), "max_flops_per_s": flops / min(walls),
            "flops_per_cpu_s": flops / max(statistics.median(cpus), 1e-9), "n": n,
            "dtype": str(dtype).split(".")[-1]}


@contextlib.contextmanager
def matmul_tf32(enabled: bool) -> Iterator[None]:
    """Temporarily let CUDA matmuls use TF32 (as cuDNN convolutions do by default)."""
    previous = torch.backends.cuda.matmul.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = enabled
    try:
        yield
    finally:
        torch.backends.cuda.matmul.allow_tf32 = previous


def measure_peak(key: str, device: str, size: int | None = None, n_repeat: int = 5) -> dict[str, Any]:
    """GEMM peak of one compute dtype key of PEAK_DTYPES ("tf32": fp32 matmul with TF32 allowed)."""
    with matmul_tf32(key == "tf32"):
        return measure_gemm_peak(PEAK_DTYPES[key], device, size, n_repeat)


def measure_peaks(device: str, size: int | None) -> dict[str, dict[str, Any]]:
    """GEMM peaks per compute dtype: fp32, bf16 (+ tf32, fp16 on CUDA)."""
    keys = ("fp32", "bf16") + (("tf32", "fp16") if device == "cuda" else ())
    return {key: measure_peak(key, device, size) for key in keys}


def compute_dtype_key(amp: str | None, device: str) -> str:
    """Peak to compare a case with: the dtype its convolutions run in."""
    if amp is not None:
        return amp
    if device == "cuda" and torch.backends.cudnn.allow_tf32:
        return "tf32"  # cuDNN convolutions use TF32 for fp32 tensors by default
    return "fp32"
