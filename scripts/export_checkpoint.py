"""Strip a training checkpoint down to what inference needs: the network's config and weights.

    python scripts/export_checkpoint.py results/RUN/best.pth checkpoints/NAME.pth --note "trained on ..."

The output holds ``model``, ``model_config``, the training options (``args``; the data options apart, under
``trained_on``, so that ``--evaluate`` does not inherit a folder or crop the user lacks), the checkpoint's
validation metrics and a free-text ``note``; no optimiser, scheduler or RNG state. It loads with
``torch.load(..., weights_only=True)`` and works with ``main.py --evaluate`` / ``--predict`` and as
``--init-from`` for fine-tuning (not ``--resume``: there is no optimiser state to continue).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", type=Path, help="a training checkpoint (best.pth / last.pth)")
    parser.add_argument("out", type=Path, help="the inference checkpoint to write")
    parser.add_argument("--note", default="", help="what the weights were trained on (stored in the file)")
    args = parser.parse_args(argv)
    import helper
    try:
        helper.check_output_file(args.out, "out")
        state = helper.load_checkpoint(args.checkpoint)
    except (FileNotFoundError, ValueError, helper.WriteError) as exc:
        parser.error(str(exc))
    if "model" not in state or "model_config" not in state:
        parser.error(f"{args.checkpoint} holds no network (model / model_config missing)")
    from evaluate import DATA_PATH_OPTIONS, DATA_VALUE_OPTIONS
    # The training data's folders and crop would be inherited by --evaluate on the user's machine: keep them
    # under "trained_on" only, so evaluation and prediction use the user's data at their defaults.
    train_args = dict(state.get("args", {}))
    trained_on = {name: train_args.pop(name) for name in (*DATA_PATH_OPTIONS, *DATA_VALUE_OPTIONS) if name in train_args}
    slim = {"model": state["model"], "model_config": state["model_config"], "args": train_args,
            "trained_on": trained_on,
            "metrics": state.get("metrics", {}), "step": state.get("step"), "note": args.note,
            "torch_version": state.get("torch_version")}
    try:
        helper.save_checkpoint(args.out, slim)
    except helper.WriteError as exc:  # a full disk: one line, nothing half-written
        parser.error(str(exc))
    print(f"{args.out}: {args.out.stat().st_size / 1e6:.1f} MB (weights of {args.checkpoint}, step {slim['step']})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
