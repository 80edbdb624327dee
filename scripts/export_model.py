r"""Export a checkpoint for deployment: one program ``forward(rgb, sparse) -> depth`` with the scaffold fill inside.

Example:
    python scripts/export_model.py checkpoints/synthetic_kitti_scale_d_select.pth --format export --out m.pt2
    python -c "import torch; m = torch.export.load('m.pt2').module(); print(m(rgb, sparse).shape)"

``rgb``: N x 3 x H x W float32 in 0..255 (ignored by depth-only networks), ``sparse``: N x 1 x H x W float32
metres (0 = no point); the output is N x 1 x H x W float32 metres. Batch, height and width are dynamic.
``--format export`` writes a ``torch.export`` ExportedProgram (.pt2); ``--format onnx`` an ONNX model through
``torch.onnx.export(dynamo=True)`` (needs ``pip install -r requirements-export.txt``). The program is checked
against the eager module at two sizes before the file is kept.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

if __package__ in (None, ""):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from helper import atomic_write, check_output_file, one_line  # noqa: E402

CHECK_SIZES = ((75, 123), (96, 320))  # (H, W): one off the network's stride, one on it
TOLERANCE_M = 1e-3


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint", type=Path, help="a main.py checkpoint (.pth)")
    parser.add_argument("--format", default="export", choices=("export", "onnx"),
                        help="export: torch.export ExportedProgram (.pt2); onnx: ONNX model (default export)")
    parser.add_argument("--out", type=Path, required=True, help="the file to write (.pt2 / .onnx)")
    parser.add_argument("--keep-lidar", action="store_true",
                        help="the LiDAR's own depth at its pixels in the output (main.py --keep-lidar)")
    return parser.parse_args(argv)


def max_difference(program, module, sizes=CHECK_SIZES) -> float:
    """Largest |exported - eager| (metres) over the example inputs of ``sizes``."""
    import torch

    from deploy import example_inputs
    worst = 0.0
    with torch.no_grad():
        for height, width in sizes:
            rgb, sparse = example_inputs(height, width)
            worst = max(worst, float((program(rgb, sparse) - module(rgb, sparse)).abs().max()))
    return worst


def export_onnx(module, path: Path) -> None:
    import torch

    from deploy import example_inputs
    dims = {0: torch.export.Dim.DYNAMIC, 2: torch.export.Dim.DYNAMIC, 3: torch.export.Dim.DYNAMIC}
    with torch.no_grad():
        program = torch.onnx.export(module, example_inputs(), dynamo=True, input_names=["rgb", "sparse"],
                                    output_names=["depth"], dynamic_shapes={"rgb": dims, "sparse": dims})
    atomic_write(path, lambda handle: handle.write(program.model_proto.SerializeToString()))


def onnx_runner(path: Path):
    """A callable (rgb, sparse) -> depth tensor running the ONNX file with ONNX Runtime."""
    import numpy as np
    import onnxruntime
    import torch
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])

    def run(rgb, sparse):
        (depth,) = session.run(None, {"rgb": rgb.numpy().astype(np.float32), "sparse": sparse.numpy().astype(np.float32)})
        return torch.from_numpy(depth)
    return run


def main(argv: list[str] | None = None) -> int:
    """Bad input (an unreadable checkpoint, an --out that cannot be written, missing ONNX packages) is one line,
    rc 2, before any export work; a program that disagrees with the eager module is rc 1 and not written."""
    args = parse_args(argv)
    try:
        check_output_file(args.out, "--out")
        if args.format == "onnx":
            missing = [name for name in ("onnx", "onnxscript", "onnxruntime") if not _importable(name)]
            if missing:
                raise ValueError(f"--format onnx needs {', '.join(missing)}: "
                                 ".venv/bin/pip install -r requirements-export.txt")
        from deploy import export_program, load_deployed
        from wiring import InputError
    except (OSError, ValueError) as exc:
        print(f"export_model.py: error: {one_line(exc)}", file=sys.stderr)
        return 2
    try:
        module = load_deployed(args.checkpoint, args.keep_lidar)
    except (OSError, ValueError, InputError) as exc:
        print(f"export_model.py: error: {one_line(exc)}", file=sys.stderr)
        return 2
    import torch
    if args.format == "export":
        program = export_program(module)
        worst = max_difference(program.module(), module)
        if worst > TOLERANCE_M:
            print(f"export_model.py: the exported program differs from the module by {worst:.4g} m: not written",
                  file=sys.stderr)
            return 1
        atomic_write(args.out, lambda handle: torch.export.save(program, handle))
    else:
        export_onnx(module, args.out)
        worst = max_difference(onnx_runner(args.out), module)
        if worst > TOLERANCE_M:
            args.out.unlink()
            print(f"export_model.py: ONNX Runtime's output differs from the module by {worst:.4g} m: removed",
                  file=sys.stderr)
            return 1
    print(f"{args.out}: {args.format} of {args.checkpoint} (input {module.net.modality}, scaffold "
          f"{module.net.scaffold}{', keep-lidar' if args.keep_lidar else ''}); forward(rgb N x 3 x H x W 0..255, "
          f"sparse N x 1 x H x W metres) -> N x 1 x H x W metres; max |program - eager| {worst:.2g} m at "
          f"{', '.join(f'{h} x {w}' for h, w in CHECK_SIZES)}")
    return 0


def _importable(name: str) -> bool:
    import importlib.util
    return importlib.util.find_spec(name) is not None


if __name__ == "__main__":
    sys.exit(main())
