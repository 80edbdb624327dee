"""The ``deploy`` section of scripts/benchmark.py: milliseconds per frame of each shipped checkpoint as a user
runs it, at ``--height`` x ``--width`` (default 352 x 1216), batch 1, per thread count:

- ``eager``: ``main.py --predict``'s path, the OpenCV fill (scaffold.py, on the CPU) and the network in eager fp32;
  ``fill_opencv`` is that fill alone, so ``fill_share`` = fill_opencv / eager;
- ``deployed``: ``deploy.DeployedNet`` in eager mode, the fill in torch (``baselines.torch_fill``);
- ``export``: the same module as a ``torch.export`` program (``scripts/export_model.py --format export``);
- ``onnxruntime``: the ONNX export run by ONNX Runtime on the CPU, when its packages are installed
  (``requirements-export.txt``), with as many intra-op threads (when they are missing or the export fails, the
  log says so and the row has no ``onnxruntime``).

All in this process, one after another, medians of ``--iters`` after ``--warmup``; ratios are against ``eager``
at the same thread count.
"""
from __future__ import annotations

import tempfile
from pathlib import Path
from typing import Any, Callable

import torch

from benchmarks.common import time_iterations

CHECKPOINTS = Path(__file__).resolve().parents[1] / "checkpoints"


def deploy_section(args, log: Callable[[str], None]) -> dict[str, Any]:
    from deploy import example_inputs, export_program, load_deployed
    from scaffold import scaffold_fill
    from wiring import load_model
    threads = (args.threads,) if args.threads else (1, 2)
    rgb, sparse = _frame(args.height, args.width, example_inputs)
    results: dict[str, Any] = {"size": f"{args.height} x {args.width}", "threads": list(threads), "checkpoints": {}}
    saved_threads = torch.get_num_threads()
    for checkpoint in sorted(CHECKPOINTS.glob("*.pth")):
        module = load_deployed(checkpoint)  # its network fills in torch: the eager case loads its own
        net, _ = load_model(checkpoint, torch.device("cpu"))
        batch = {key: value for key, value in (("rgb", rgb), ("d", sparse)) if key in net.modality}
        log(f"  {checkpoint.name}: exporting ...")
        program = export_program(module).module()
        scratch = tempfile.TemporaryDirectory(prefix="s2d_onnx_")
        onnx_run = _onnx_session(module, Path(scratch.name), log)
        rows = {}
        for n_threads in threads:
            torch.set_num_threads(n_threads)
            cases = {"eager": lambda: net(batch), "fill_opencv": lambda: scaffold_fill(sparse, net.scaffold),
                     "deployed": lambda: module(rgb, sparse), "export": lambda: program(rgb, sparse)}
            if onnx_run is not None:
                run = onnx_run(n_threads)
                cases["onnxruntime"] = lambda run=run: run(rgb, sparse)
            row = {}
            with torch.inference_mode():
                for name, step in cases.items():
                    row[name] = time_iterations(step, args.iters, args.warmup, "cpu")["median_s"] * 1e3
            eager = row["eager"]
            row = {name: {"ms": ms, "vs_eager": eager / ms} for name, ms in row.items()}
            row["fill_share_of_eager"] = row["fill_opencv"]["ms"] / eager
            rows[str(n_threads)] = row
            log(f"    {n_threads} thread(s): " + ", ".join(f"{name} {value['ms']:.0f} ms"
                                                         for name, value in row.items() if isinstance(value, dict)))
        results["checkpoints"][checkpoint.name] = rows
        scratch.cleanup()
    torch.set_num_threads(saved_threads)
    return results


def _frame(height: int, width: int, example_inputs) -> tuple[torch.Tensor, torch.Tensor]:
    """A real KITTI frame when ../shared/realdata has one at this size, else the synthetic example inputs."""
    root = Path(__file__).resolve().parents[2] / "shared" / "realdata" / "kitti_dc_gt"
    crops = sorted((root / "depth_selection" / "val_selection_cropped" / "velodyne_raw").glob("*.png"))
    if crops and (height, width) == (352, 1216):
        from dataloaders.depth_io import read_depth_png, read_rgb
        sparse = read_depth_png(crops[0])
        image = crops[0].parent.parent / "image" / crops[0].name.replace("_velodyne_raw_", "_image_")
        rgb = read_rgb(image) if image.is_file() else None
        if rgb is not None and rgb.shape[:2] == sparse.shape:
            return (torch.from_numpy(rgb.transpose(2, 0, 1).copy()).float()[None],
                    torch.from_numpy(sparse)[None, None])
    return example_inputs(height, width)


def _onnx_session(module, folder: Path, log: Callable[[str], None]):
    """A factory threads -> (rgb, sparse) -> output of ONNX Runtime on the module's ONNX export (written into
    ``folder``); None when the ONNX packages are missing or the export fails (logged)."""
    import importlib.util
    if any(importlib.util.find_spec(name) is None for name in ("onnx", "onnxscript", "onnxruntime")):
        log("    ONNX Runtime: not installed (pip install -r requirements-export.txt): not timed")
        return None
    import onnxruntime

    from scripts.export_model import export_onnx
    path = folder / "model.onnx"
    try:
        export_onnx(module, path)
    except Exception as exc:  # noqa: BLE001 (any exporter failure: the other cases are still timed)
        log(f"    ONNX export failed, not timed: {type(exc).__name__}: {str(exc).splitlines()[0][:200]}")
        return None

    def make(n_threads: int):
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = n_threads
        session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        return lambda rgb, sparse: session.run(None, {"rgb": rgb.numpy(), "sparse": sparse.numpy()})
    return make
