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
           "amp_forward_speedup": 3.0, "amp_train_speedup": 2.0, "pose_cache_epoch2_speedup": 5.0,
           "feature_reuse_speedup_per_core": 2.5, "table_sample_load_s": 0.1, "kitti_precompute_hours_16_cores": 2.0,
           "table_poses_identical_fraction": 1.0}
UPPER_BOUNDS = {"table_sample_load_s", "kitti_precompute_hours_16_cores"}  # met when value <= threshold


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
            upper = name in UPPER_BOUNDS
            rows.append({"target": name, "value": value, "threshold": TARGETS[name],
                         "met": value <= TARGETS[name] if upper else value >= TARGETS[name],
                         "direction": "<=" if upper else ">=", "detail": detail})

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
    poses = results.get("poses", {})
    sift = poses.get("sift", {})
    if sift:
        add("feature_reuse_speedup_per_core", sift["speedup_per_core"],
            f"SIFT at {sift['image_hw'][0]} x {sift['image_hw'][1]}, CPU s per pair per-pair path / per-frame "
            f"features (wall {sift['speedup_wall']:.2f}x), {sift['n_pairs']} pairs of --pose-drive")
        add("table_poses_identical_fraction", sift.get("table_identical_fraction"),
            f"poses read back from the pose table equal to the per-pair estimates, {sift['n_pairs']} pairs")
    table = poses.get("loader", {}).get("with_table")
    if table:
        add("table_sample_load_s", table["mean_s"], f"mean wall s per sparse+photo sample, one loader worker, "
            f"{table['image_hw'][0]} x {table['image_hw'][1]} (median {table['median_s']:.3f} s, CPU "
            f"{table.get('cpu_mean_s', math.nan):.3f} s)")
    estimate = poses.get("kitti_estimate")
    if estimate:
        add("kitti_precompute_hours_16_cores", estimate["hours"],
            f"{estimate['pairs']} pairs x this run's per-frame CPU s per pair / {estimate['cores']} cores "
            f"(by this loaded machine's wall time {estimate['hours_by_wall']:.2f} h)")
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
        if "error" not in row and "data_per_step" in row:
            lines.append(f"  {row.get('train_mode', 'dense')}, {row.get('workers')} workers: per step data "
                         f"{row['data_per_step']['median_s']:.3f} s, compute {row['compute_per_step']['median_s']:.3f} s "
                         f"(medians; means {row['data_per_step']['mean_s']:.3f} / {row['compute_per_step']['mean_s']:.3f} s)")
    if "poses" in results:
        lines += ["", f"poses ({results['poses'].get('drive', '')}):"] + _pose_lines(results["poses"])
    if "deploy" in results:
        lines += ["", f"deploy (ms per {results['deploy']['size']} frame, batch 1; x = speed-up over eager):"]
        for name, by_threads in results["deploy"]["checkpoints"].items():
            for n_threads, row in by_threads.items():
                cases = ", ".join(f"{case} {value['ms']:.0f} ms ({value['vs_eager']:.2f}x)"
                                  for case, value in row.items() if isinstance(value, dict))
                lines.append(f"  {name}, {n_threads} thread(s): {cases}; OpenCV fill "
                             f"{row['fill_share_of_eager']:.0%} of eager")
    if results.get("targets"):
        lines += ["", "targets:"]
        lines += [f"  {'MET ' if t['met'] else 'MISS'} {t['target']:<28} {t['value']:.3g} ({t.get('direction', '>=')} "
                  f"{t['threshold']:g}; "
                  f"{t['detail']})" for t in results["targets"]]
    return "\n".join(lines)


def _pose_lines(poses: dict[str, Any]) -> list[str]:
    """The poses section: feature reuse, table identity, loader with / without tables, estimate, accuracy."""
    lines = []
    for method in ("sift", "orb"):
        row = poses.get(method)
        if not row:
            continue
        pair, frame = row["per_pair"], row["per_frame"]
        lines.append(f"  {method} at {row['image_hw'][0]} x {row['image_hw'][1]}, {row['n_pairs']} pairs of "
                     f"{row['n_frames']} frames, one process, one OpenCV thread:")
        lines.append(f"    per-pair path   {pair['pairs_per_cpu_s']:6.2f} pairs per CPU s ({pair['cpu_s_per_pair']:.3f} "
                     f"CPU s, {pair['wall_s_per_pair']:.3f} wall s per pair)")
        lines.append(f"    per-frame reuse {frame['pairs_per_cpu_s']:6.2f} pairs per CPU s ({frame['cpu_s_per_pair']:.3f} "
                     f"CPU s, {frame['wall_s_per_pair']:.3f} wall s per pair; {frame['detections_per_pair']:.2f} "
                     f"detections per pair)")
        lines.append(f"    speed-up per core x{row['speedup_per_core']:.2f} (wall x{row['speedup_wall']:.2f}); identical "
                     f"poses {row['identical_fraction']:.0%}"
                     + (f", read back from the table {row['table_identical_fraction']:.0%}"
                        if "table_identical_fraction" in row else "") + f"; success {row['success_rate']:.0%}")
    loader = poses.get("loader", {})
    for name in ("with_table", "without_table", "per_pair_cache"):
        if name in loader:
            row = loader[name]
            lines.append(f"  loader {name:<14} {row['samples_per_s']:7.2f} samples/s per worker (mean "
                         f"{row['mean_s']:.3f} s, median {row['median_s']:.3f} s, max {row['max_s']:.3f} s, CPU "
                         f"{row['cpu_mean_s']:.3f} s per sample, {row['n_samples']} samples at "
                         f"{row['image_hw'][0]} x {row['image_hw'][1]})")
    estimate = poses.get("kitti_estimate")
    if estimate:
        lines.append(f"  KITTI train split ({estimate['frames']} frames x {estimate['near_frames']}): "
                     f"{estimate['hours']:.2f} h on {estimate['cores']} cores with the tables' per-frame reuse "
                     f"({estimate['hours_by_wall']:.2f} h by this run's wall time; per-pair path "
                     f"{estimate['hours_per_pair_path']:.2f} h)")
    for method, drives in poses.get("accuracy", {}).items():
        if method == "skipped":
            lines.append(f"  accuracy: skipped ({drives})")
            continue
        for drive, row in drives.items():
            if drive == "seconds":
                continue
            for ref in ("oxts_velocity", "oxts_gps"):
                r = row[ref]
                lines.append(f"  {method} vs {ref:<13} {drive}: {row['n_pairs']} pairs, success {r['success_rate']:.0%}, "
                             f"median rotation {r['median_rot_err_deg']:.3f} deg, translation "
                             f"{100 * r['median_trans_err_rel']:.2f} %")
    return lines
