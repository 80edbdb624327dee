"""Targets and the printed table of a benchmark run.

Owns ``TARGETS`` (thresholds, defined at 352 x 1216), ``evaluate_targets`` (which of them this run
measured and met) and ``format_table`` (the human-readable report of the results dict; the JSON
output is the dict itself, written by ``scripts/benchmark.py``).
"""
from __future__ import annotations

import math
from typing import Any

TARGET_HW = (352, 1216)
TARGETS = {"fp32_forward_peak_fraction": 0.70, "fp32_train_peak_fraction": 0.60,
           "amp_forward_speedup": 3.0, "amp_train_speedup": 2.0, "pose_cache_epoch2_speedup": 5.0}


def _best_amp(rows: dict[str, dict], amp: str) -> tuple[str | None, float | None]:
    """The fastest eager variant that uses ``amp`` (plain or with channels_last): (name, speed-up)."""
    candidates = [(row["speedup"], name) for name, row in rows.items()
                  if row.get("speedup") and f"amp_{amp}" in name and "compile" not in name]
    if not candidates:
        return None, None
    speedup, name = max(candidates)
    return name, speedup


def evaluate_targets(results: dict[str, Any], image_hw: tuple[int, int]) -> list[dict[str, Any]]:
    """Each target of TARGETS that this run measured: value, threshold, met. The network targets
    are defined at 352 x 1216; at another size the detail says so."""
    rows = []
    size_note = "" if tuple(image_hw) == TARGET_HW else f" [at {image_hw[0]} x {image_hw[1]}, target is for 352 x 1216]"

    def add(name: str, value: float | None, detail: str) -> None:
        if value is not None and not math.isnan(value):
            rows.append({"target": name, "value": value, "threshold": TARGETS[name],
                         "met": value >= TARGETS[name], "detail": detail})

    model = results.get("model", {})
    for mode, name in (("infer", "fp32_forward_peak_fraction"), ("train", "fp32_train_peak_fraction")):
        row = model.get(mode, {})
        add(name, row.get("fraction_of_peak"), f"fp32 {mode} vs the GEMM peak re-measured with it; by CPU "
            f"time {_pct(row.get('fraction_of_peak_cpu_time'))}, CPU use {_pct(row.get('cpu_utilisation'))}{size_note}")
    levers = results.get("levers", {})
    for mode, name in (("infer", "amp_forward_speedup"), ("train", "amp_train_speedup")):
        variant, speedup = _best_amp(levers.get(mode, {}), "bf16")
        add(name, speedup, f"best bf16 variant: {variant}{size_note}")
    loader = results.get("data", {}).get("loader", {})
    add("pose_cache_epoch2_speedup", loader.get("speedup_epoch2_vs_cold"),
        f"second epoch vs cold first epoch (replaying epoch 1's draws: "
        f"{loader.get('speedup_warm_replay_vs_cold', math.nan):.2f}x)")
    return rows


def _fmt(value: Any, spec: str = ".3g") -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return format(value, spec) if isinstance(value, (int, float)) else str(value)


def _pct(value: float | None) -> str:
    return "-" if value is None else f"{100 * value:.1f}%"


CASE_HEADER = (f"  {'case':<36} {'median':>12} {'samples/s':>10} {'of peak':>8} {'by CPU t':>8} "
               f"{'CPU use':>7} {'speed-up':>8} {'peak mem':>10}")


def _case_row(name: str, row: dict[str, Any]) -> str:
    """One timed case: median, samples/s, fraction of the (re-measured) peak of its dtype by wall
    clock and by CPU time, CPU utilisation, speed-up over fp32 eager, peak memory."""
    if "error" in row:
        return f"  {name:<36} ERROR {row['error'][:100]}"
    return (f"  {name:<36} {row['median_s'] * 1e3:9.1f} ms {row['samples_per_s']:10.3f} "
            f"{_pct(row.get('fraction_of_peak')):>8} {_pct(row.get('fraction_of_peak_cpu_time')):>8} "
            f"{_pct(row.get('cpu_utilisation')):>7} {_fmt(row.get('speedup'), '.2f'):>8} "
            f"{row['peak_mem_mib']:6.0f} MiB  {row.get('peak_dtype', '')}")


def format_table(results: dict[str, Any]) -> str:
    machine, config = results["machine"], results["config"]
    flags = ", ".join(f for f, on in machine["cpu_flags"].items() if on) or "none"
    lines = [f"machine: {machine['cpu']} ({machine['n_cpus']} CPUs, torch threads {machine['torch_threads']}, "
             f"flags {flags}){' + ' + machine['gpu'] if 'gpu' in machine else ''}",
             f"load average (1/5/15 min) at start {machine['load_avg_1_5_15min_start']}, "
             f"at end {machine.get('load_avg_1_5_15min_end')}",
             f"config: {config['modality']} ResNet-{config['layers']}, batch {config['batch_size']}, device "
             f"{machine['device']}; network cases at {config['height']} x {config['width']}, "
             f"median of {config['iters']} after {config['warmup']} warm-up"]
    if "peaks" in results:
        lines.append("GEMM peak: " + ", ".join(f"{k} {v['flops_per_s'] / 1e9:.1f} GFLOP/s (n={v['n']})"
                                               for k, v in results["peaks"].items()))
    if "flops" in results:
        lines.append(f"FLOPs: forward {results['flops']['forward'] / 1e9:.1f} GFLOP, training step "
                     f"(fwd+bwd) {results['flops']['train_step'] / 1e9:.1f} GFLOP (conv/matmul only)")
    header = CASE_HEADER
    if "model" in results:
        lines += ["", "model (fp32 eager):", header]
        lines += [_case_row(mode, row) for mode, row in results["model"].items()]
    for mode in ("infer", "train"):
        if mode in results.get("levers", {}):
            lines += ["", f"levers, {mode}:", header]
            lines += [_case_row(name, row) for name, row in results["levers"][mode].items()]
    for amp, row in results.get("levers", {}).get("amp_accuracy", {}).items():
        lines.append(f"  {amp} vs fp32 prediction: " + (row["error"] if "error" in row else
                     f"relative RMSE {row['rel_rmse']:.2e}, max |diff| {row['max_abs_diff_m']:.3g} m "
                     f"(untrained net, BN calibrated on the inputs)"))
    if "data" in results:
        lines += ["", f"data ({results['data'].get('root', '')}):"]
        data = results["data"]
        if "error" in data:
            lines.append(f"  ERROR {data['error']}")
        loader = data.get("loader", {})
        for name in ("sparse_only", "photo_no_cache", "photo_cold_epoch1", "photo_epoch2", "photo_warm_replay_epoch1"):
            if name in loader:
                row = loader[name]
                extra = f", {row['new_cache_entries']} new cache entries" if "new_cache_entries" in row else ""
                lines.append(f"  loader {name:<28} {row['samples_per_s']:8.2f} samples/s "
                             f"({row['n_samples']} samples in {row['seconds']:.2f} s{extra})")
        if loader:
            lines.append(f"  pose cache speed-up: second epoch x{loader['speedup_epoch2_vs_cold']:.2f}, "
                         f"replayed first epoch x{loader['speedup_warm_replay_vs_cold']:.2f} "
                         f"(near_window {loader['near_window']}, batch {loader['n_batch']}, "
                         f"{loader['n_workers']} workers)")
        pnp = data.get("pnp", {})
        for method in ("sift", "orb"):
            if method in pnp:
                lines.append(f"  PnP {method}: {pnp[method]['median_s'] * 1e3:.1f} ms per pair (median of "
                             f"{pnp['n_pairs']}, {pnp['image_hw'][0]} x {pnp['image_hw'][1]}), "
                             f"success {pnp[method]['success_rate']:.0%}")
    if "train_run" in results:
        row = results["train_run"]
        lines += ["", "training run:"]
        lines.append(f"  ERROR {row['error']}" if "error" in row else
                     f"  {row['steps']} steps in {row['seconds']:.1f} s: {row['samples_per_s']:.2f} samples/s "
                     f"after the first step ({row['first_step_s']:.1f} s), data wait "
                     f"{row['data_wait_fraction']:.0%}, peak {row['peak_mem_mib']:.0f} MiB, "
                     f"last loss {row['loss']:.3g}, images {row['image_hw']}")
    if results.get("targets"):
        lines += ["", "targets:"]
        lines += [f"  {'MET ' if t['met'] else 'MISS'} {t['target']:<28} {t['value']:.3g} (>= {t['threshold']:g}; "
                  f"{t['detail']})" for t in results["targets"]]
    return "\n".join(lines)
