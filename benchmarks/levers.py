"""The ``levers`` section: every speed option on and off, as speed-ups over fp32 eager.

Owns the lever variants (``lever_variants``: autocast, channels_last, torch.compile with and
without freezing, cudnn.benchmark, oneDNN off, no_grad vs inference_mode), the ``--levers``
selection (``selected_levers``) and ``levers_section``, which times them and adds the autocast
accuracy check.
"""
from __future__ import annotations

from typing import TYPE_CHECKING, Any

from benchmarks.network import base_spec, with_efficiency, with_peak

if TYPE_CHECKING:
    from benchmarks.runner import CaseRunner


def lever_variants(device: str, compile_ok: bool, mode: str) -> dict[str, dict[str, Any]]:
    """Name -> spec overrides of every lever (and useful combinations) for ``mode``."""
    amps = ("bf16", "fp16") if device == "cuda" else ("bf16",)
    variants: dict[str, dict[str, Any]] = {"fp32": {}}
    for amp in amps:
        variants[f"amp_{amp}"] = {"amp": amp}
    variants["channels_last"] = {"channels_last": True}
    for amp in amps:
        variants[f"channels_last+amp_{amp}"] = {"channels_last": True, "amp": amp}
    if compile_ok:
        variants["compile"] = {"compile": True}
        if mode == "infer":
            variants["compile_freezing"] = {"compile": True, "freezing": True}
        variants[f"compile+channels_last+amp_{amps[0]}"] = {"compile": True, "channels_last": True, "amp": amps[0]}
    if device == "cuda":
        variants["cudnn_benchmark"] = {"cudnn_benchmark": True}
        variants[f"cudnn_benchmark+channels_last+amp_{amps[0]}"] = {
            "cudnn_benchmark": True, "channels_last": True, "amp": amps[0]}
    else:
        variants["mkldnn_off"] = {"mkldnn": False}
    if mode == "infer":
        variants["no_grad_not_inference_mode"] = {"grad_mode": "no_grad"}
    return variants


def selected_levers(args, device: str, mode: str) -> dict[str, dict[str, Any]]:
    """The variants of --levers (all by default) that exist for ``mode``, fp32 baseline first.
    Raises ValueError naming a --levers entry that no mode has."""
    variants = lever_variants(device, not args.no_compile, mode)
    if args.levers is None:
        return variants
    known = set().union(*(lever_variants(device, not args.no_compile, m) for m in ("infer", "train")))
    unknown = sorted(set(args.levers) - known)
    if unknown:
        raise ValueError(f"--levers: unknown variant(s) {', '.join(unknown)} on {device}"
                         f"{' with --no-compile' if args.no_compile else ''}; known: {', '.join(sorted(known))}")
    return {name: overrides for name, overrides in variants.items() if name == "fp32" or name in args.levers}


def levers_section(args, device: str, runner: CaseRunner, flops: dict[str, int], peaks: dict) -> dict[str, Any]:
    """Every lever on/off, as speed-ups over fp32 eager, plus the autocast accuracy check."""
    out: dict[str, Any] = {}
    for mode in args.lever_modes:
        flop_count = flops["forward" if mode == "infer" else "train_step"]
        rows = {}
        for name, overrides in selected_levers(args, device, mode).items():
            spec = with_peak(dict(base_spec(args, device), mode=mode, **overrides), peaks)
            result = runner(spec, f"lever {mode} {name}")
            rows[name] = with_efficiency(result, flop_count, peaks, spec["peak_key"])
        baseline = rows["fp32"].get("median_s")
        for row in rows.values():
            if baseline and "median_s" in row:
                row["speedup"] = baseline / row["median_s"]
        out[mode] = rows
    amps = ("bf16", "fp16") if device == "cuda" else ("bf16",)
    if args.levers is not None:
        amps = tuple(amp for amp in amps if any(f"amp_{amp}" in name for name in args.levers))
    out["amp_accuracy"] = {amp: runner(dict(base_spec(args, device, "amp_accuracy"), amp=amp),
                                       f"amp accuracy {amp}") for amp in amps}
    return out
