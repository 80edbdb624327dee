"""The ``model`` section and the network cases every section times.

Owns the random inputs (``make_batch``), the network (``build_model``), FLOP counting
(``count_flops``, conv/matmul only), the timed step of a case (``make_step``, ``make_train_step``),
the case workers ``run_model_case`` (one timed configuration) and ``run_amp_accuracy`` (autocast
vs fp32 prediction), the case specs (``base_spec``, ``with_peak``), the FLOP-rate bookkeeping
(``with_efficiency``) and ``model_section`` (fp32 eager inference and training step).
"""
from __future__ import annotations

import argparse
import contextlib
import math
import os
from typing import TYPE_CHECKING, Any, Callable

import torch
from torch.utils.flop_counter import FlopCounterMode

from benchmarks.common import PeakMemory, apply_backend_flags, autocast_context, time_iterations
from benchmarks.peak import compute_dtype_key, measure_peak
from criteria import MaskedMSELoss
from model import DepthCompletionNet, required_keys

if TYPE_CHECKING:
    from benchmarks.runner import CaseRunner

SPARSE_DENSITY = 0.05  # share of pixels with a LiDAR point at 352 x 1216 (64-beam Velodyne, ~5 %)
GT_DENSITY = 0.30  # semi-dense ground truth
MAX_DEPTH_M = 80.0
LR = 1e-5


# ============================================================================ inputs, model, FLOPs

def make_batch(modality: str, n_batch: int, height: int, width: int, device: str | torch.device,
               seed: int, channels_last: bool = False) -> dict[str, torch.Tensor]:
    """Random inputs shaped like the loader's batch.

    Returns "d" (N x 1 x H x W metres, ~5 % of pixels in 1..80 m, else 0), "gt" (N x 1 x H x W metres,
    ~30 % valid), "rgb" (N x 3 x H x W, 0..255) and "g" (N x 1 x H x W luma, 0..255).
    """
    generator = torch.Generator().manual_seed(seed)
    shape = (n_batch, 1, height, width)

    def sparse(density: float) -> torch.Tensor:
        depth = 1.0 + (MAX_DEPTH_M - 1.0) * torch.rand(shape, generator=generator)
        return depth * (torch.rand(shape, generator=generator) < density)

    rgb = 255.0 * torch.rand((n_batch, 3, height, width), generator=generator)
    grey = (0.299 * rgb[:, 0:1] + 0.587 * rgb[:, 1:2] + 0.114 * rgb[:, 2:3])
    batch = {"d": sparse(SPARSE_DENSITY), "gt": sparse(GT_DENSITY), "rgb": rgb, "g": grey}
    memory_format = torch.channels_last if channels_last else torch.contiguous_format
    return {key: value.to(device).contiguous(memory_format=memory_format) for key, value in batch.items()}


def network_inputs(batch: dict[str, torch.Tensor], modality: str) -> dict[str, torch.Tensor]:
    """Only the tensors the network reads for ``modality``."""
    return {key: batch[key] for key in required_keys(modality)}


def build_model(modality: str, layers: int, device: str | torch.device, seed: int,
                channels_last: bool = False) -> DepthCompletionNet:
    """The network with the weights drawn from ``seed`` on ``device`` (channels-last when asked)."""
    torch.manual_seed(seed)
    model = DepthCompletionNet(modality=modality, layers=layers).to(device)
    if channels_last:
        model = model.to(memory_format=torch.channels_last)
    return model


def _count(model: DepthCompletionNet, batch: dict[str, torch.Tensor], train: bool) -> int:
    """FLOPs of a forward pass (eval, no grad) or of forward + backward of the mean (train)."""
    counter = FlopCounterMode(display=False)
    if train:
        model.train()
        with counter:
            model(batch).mean().backward()
    else:
        model.eval()
        with counter, torch.no_grad():
            model(batch)
    return int(counter.get_total_flops())


def count_flops(modality: str, layers: int, n_batch: int, height: int, width: int, train: bool) -> int:
    """FLOPs of one forward pass (``train`` False) or forward + backward (``train`` True) of
    ``n_batch`` samples at height x width. Counted on the meta device (no compute); convolutions and
    matmuls only, so BN/activations/loss/Adam are not included."""
    try:
        with torch.device("meta"):
            model = DepthCompletionNet(modality=modality, layers=layers)
        batch = {k: torch.empty(n_batch, c, height, width, device="meta")
                 for k, c in (("d", 1), ("rgb", 3), ("g", 1))}
        return _count(model, network_inputs(batch, modality), train)
    except (NotImplementedError, RuntimeError):  # an op without a meta kernel: count for real
        model = build_model(modality, layers, "cpu", 0)
        batch = make_batch(modality, n_batch, height, width, "cpu", 0)
        return _count(model, network_inputs(batch, modality), train)


# ============================================================================ one timed case

def inductor_freezing(enabled: bool) -> contextlib.AbstractContextManager:
    """Inductor "freezing" (weights treated as constants: BN folded into convs, oneDNN weights
    pre-packed once) for inference; it only acts while torch.compile compiles, i.e. the first call."""
    if not enabled:
        return contextlib.nullcontext()
    import torch._inductor.config as inductor_config
    return inductor_config.patch(freezing=True)


def grad_context(grad_mode: str) -> contextlib.AbstractContextManager:
    return torch.inference_mode() if grad_mode == "inference" else torch.no_grad()


def make_train_step(net: Callable, model: torch.nn.Module, device: str,
                    amp: str | None) -> Callable[[dict[str, torch.Tensor], torch.Tensor], torch.Tensor]:
    """``step(inputs, gt)``: zero grads, forward under autocast (``net``: the model or its compiled
    form), masked MSE against ``gt`` (N x 1 x H x W metres) in fp32, backward (fp16: loss scaling),
    Adam step on ``model``'s parameters. Returns the loss (a 0-d tensor)."""
    optimizer = torch.optim.Adam(model.parameters(), lr=LR)
    criterion = MaskedMSELoss()
    scaler = torch.amp.GradScaler("cuda", enabled=amp == "fp16" and device == "cuda")

    def step(inputs: dict[str, torch.Tensor], gt: torch.Tensor) -> torch.Tensor:
        optimizer.zero_grad(set_to_none=True)
        with autocast_context(device, amp):
            pred = net(inputs)
        loss = criterion(pred.float(), gt)
        scaler.scale(loss).backward()
        scaler.step(optimizer)
        scaler.update()
        return loss.detach()
    return step


def make_step(spec: dict[str, Any], model: torch.nn.Module, batch: dict[str, torch.Tensor]) -> Callable[[], Any]:
    """The callable a case times: one inference forward, or one training step (masked MSE + Adam)."""
    device, amp, modality = spec["device"], spec.get("amp"), spec["modality"]
    net = torch.compile(model) if spec.get("compile") else model
    inputs = network_inputs(batch, modality)
    if spec["mode"] == "infer":
        model.eval()

        def infer() -> torch.Tensor:
            with grad_context(spec.get("grad_mode", "inference")), autocast_context(device, amp), \
                    inductor_freezing(spec.get("freezing", False)):
                return net(inputs)
        return infer
    model.train()
    train_step = make_train_step(net, model, device, amp)
    return lambda: train_step(inputs, batch["gt"])


def run_model_case(spec: dict[str, Any]) -> dict[str, Any]:
    """Time one configuration (spec: mode infer/train, amp, channels_last, compile, backend flags).

    The GEMM peak of the case's compute dtype (``spec["peak_key"]``, n = ``spec["peak_n"]``) is
    measured again right before the timed calls, so that on a shared machine the case and its peak
    see about the same contention."""
    apply_backend_flags(spec)
    device = spec["device"]
    memory = PeakMemory(device)
    model = build_model(spec["modality"], spec["layers"], device, spec["seed"], spec.get("channels_last", False))
    batch = make_batch(spec["modality"], spec["n_batch"], spec["height"], spec["width"], device,
                       spec["seed"] + 1, spec.get("channels_last", False))
    step = make_step(spec, model, batch)
    local_peak = measure_peak(spec["peak_key"], device, spec["peak_n"], n_repeat=3) if spec.get("peak_key") else None
    memory.start()
    timing = time_iterations(step, spec["iters"], spec["warmup"], device)
    result = dict(timing, **memory.result())
    result.update(samples_per_s=spec["n_batch"] / timing["median_s"], threads=torch.get_num_threads(),
                  load_avg_1min=os.getloadavg()[0], local_peak=local_peak)
    return result


def calibrate_batch_norm(model: DepthCompletionNet, inputs: dict[str, torch.Tensor]) -> None:
    """Set every BN's running statistics to those of ``inputs`` (one train-mode forward, no grad), so
    an untrained network in eval mode keeps activations at a realistic scale."""
    for module in model.modules():
        if isinstance(module, torch.nn.modules.batchnorm._BatchNorm):
            module.reset_running_stats()
            module.momentum = None  # cumulative average: exactly this batch's statistics
    model.train()
    with torch.no_grad():
        model(inputs)
    model.eval()


def run_amp_accuracy(spec: dict[str, Any]) -> dict[str, Any]:
    """Autocast vs fp32 prediction on the same inputs and weights (eval, BN calibrated on the inputs).

    Compares the unclipped depth ``output_scale x raw_output`` (metres), since the eval-mode clip at
    ``min_depth`` would hide differences of an untrained network. Returns relative RMSE
    (RMSE(amp - fp32) / RMS(fp32)), max |difference| in metres and the fp32 RMS in metres.
    """
    apply_backend_flags(spec)
    device, amp = spec["device"], spec["amp"]
    model = build_model(spec["modality"], spec["layers"], device, spec["seed"])
    batch = make_batch(spec["modality"], spec["n_batch"], spec["height"], spec["width"], device, spec["seed"] + 1)
    inputs = network_inputs(batch, spec["modality"])
    calibrate_batch_norm(model, inputs)
    with torch.inference_mode():
        reference = model.output_scale * model.raw_output(inputs).double()
        with autocast_context(device, amp):
            reduced = model.output_scale * model.raw_output(inputs).double()
    diff = reduced - reference
    rms = reference.pow(2).mean().sqrt().item()
    rmse = diff.pow(2).mean().sqrt().item()
    return {"amp": amp, "rel_rmse": rmse / rms if rms > 0 else math.nan, "rmse_m": rmse,
            "max_abs_diff_m": diff.abs().max().item(), "fp32_rms_m": rms}


# ============================================================================ case specs and the model section

def base_spec(args: argparse.Namespace, device: str, kind: str = "model") -> dict[str, Any]:
    return {"kind": kind, "modality": args.modality, "layers": args.layers, "height": args.height,
            "width": args.width, "n_batch": args.batch_size, "device": device, "iters": args.iters,
            "warmup": args.warmup, "threads": args.threads, "seed": args.seed, "amp": None,
            "channels_last": False, "compile": False, "cudnn_benchmark": False, "mkldnn": True,
            "grad_mode": "inference"}


def with_peak(spec: dict[str, Any], peaks: dict[str, dict]) -> dict[str, Any]:
    """``spec`` plus the GEMM peak its worker re-measures: dtype key and matrix size of the run's peak."""
    key = compute_dtype_key(spec["amp"], spec["device"])
    return dict(spec, peak_key=key, peak_n=peaks[key]["n"])


def with_efficiency(result: dict[str, Any], flops: int, peaks: dict[str, dict], dtype_key: str) -> dict[str, Any]:
    """Add FLOP-rate figures to a timed case: achieved FLOP/s; ``fraction_of_peak`` against the GEMM
    peak measured in the same process just before the case (``fraction_of_run_peak``: against the
    run's peak measured at the start); on the CPU also ``fraction_of_peak_cpu_time`` (FLOP per
    CPU-second of the case over that of the GEMM: the efficiency on the cores the case actually got)
    and ``cpu_utilisation`` (CPU seconds / (wall seconds x threads); < 1 means a shared machine)."""
    if "median_s" not in result:
        return result
    achieved = flops / result["median_s"]
    local = result.get("local_peak") or peaks[dtype_key]
    result.update(flops=flops, achieved_flops_per_s=achieved, peak_dtype=dtype_key,
                  fraction_of_peak=achieved / local["flops_per_s"],
                  fraction_of_run_peak=achieved / peaks[dtype_key]["flops_per_s"])
    if result.get("cpu_median_s") and result.get("mem_kind") == "rss_hwm":
        result["fraction_of_peak_cpu_time"] = flops / result["cpu_median_s"] / local["flops_per_cpu_s"]
        result["cpu_utilisation"] = result["cpu_median_s"] / (result["median_s"] * result["threads"])
    return result


def model_section(args, device: str, runner: CaseRunner, flops: dict[str, int], peaks: dict) -> dict[str, Any]:
    """fp32 eager inference and training step at the requested size."""
    out = {}
    for mode, flop_key in (("infer", "forward"), ("train", "train_step")):
        spec = with_peak(dict(base_spec(args, device), mode=mode), peaks)
        out[mode] = with_efficiency(runner(spec, f"model {mode} fp32"), flops[flop_key], peaks, spec["peak_key"])
    return out
