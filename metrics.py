"""Depth-completion error metrics with the KITTI devkit's definitions.

Per image, over the pixels where the ground truth is valid (``gt > 0``, and inside an optional
region mask), with ``d = pred - gt`` in metres:

| key | definition | unit |
| --- | --- | --- |
| ``mae`` | ``mean |d|`` | mm |
| ``rmse`` | ``sqrt(mean d^2)`` | mm |
| ``imae`` | ``mean |1/gt - 1/pred|`` | 1/km |
| ``irmse`` | ``sqrt(mean (1/gt - 1/pred)^2)`` | 1/km |
| ``log_mae`` | ``mean |e|``, ``e = log(gt) - log(pred)`` (natural log) | - |
| ``log_rmse`` | ``sqrt(mean e^2)`` | - |
| ``silog`` | ``sqrt(mean e^2 - (mean e)^2)`` | - |
| ``abs_rel`` | ``mean |d| / gt`` | fraction |
| ``sq_rel`` | ``mean d^2 / gt^2`` | fraction |
| ``delta1/2/3`` | fraction of pixels with ``max(pred/gt, gt/pred) < 1.25, 1.25^2, 1.25^3`` | fraction |
| ``n_pixels`` | number of pixels evaluated | count |

The dataset figure is the mean of the per-image values over the images (the devkit's
``statMean``), not a mean pooled over all pixels: see ``MetricAccumulator``.

Where these follow or leave the official devkit (``devkit/cpp/evaluate_depth.cpp`` of the KITTI
depth-completion / prediction development kit, function ``depthError``):
- ``silog``, ``abs_rel`` and ``sq_rel`` are returned as the devkit's ``depthError`` computes them
  (plain, not x 100). The KITTI depth *prediction* leaderboard prints ``SILog`` x 100 and
  ``sqErrorRel`` / ``absErrorRel`` in percent; multiply by 100 to compare with it.
- ``sq_rel`` is the devkit's ``d^2 / gt^2``, not the ``d^2 / gt`` of Eigen et al.
- The ``delta`` thresholds are not in the devkit; they are the usual ones of the depth literature.
- The devkit reads the prediction from a uint16 PNG (1/256 m steps, at most 255.996 m, 0 =
  missing) and fills the missing pixels by ``interpolateBackground`` before evaluation.
  ``compute_depth_metrics`` uses predictions as given, clamped below at ``MIN_PRED_DEPTH`` = 1e-3 m
  so that a prediction <= 0 gives a large but finite error instead of inf / NaN;
  ``as_devkit_scores`` turns a prediction into what the devkit scores on its saved PNG (the
  evaluation code, ``evaluate.EvaluationAccumulator``, scores that).
- Sums are taken in float64 (the devkit uses float32).
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import torch

MIN_PRED_DEPTH = 1e-3  # metres; predictions are clamped to at least this before evaluation

METRIC_KEYS = ("rmse", "mae", "irmse", "imae", "log_mae", "log_rmse", "silog",
               "abs_rel", "sq_rel", "delta1", "delta2", "delta3")

METRIC_DIRECTION = {
    "rmse": "min", "mae": "min", "irmse": "min", "imae": "min",
    "log_mae": "min", "log_rmse": "min", "silog": "min",
    "abs_rel": "min", "sq_rel": "min",
    "delta1": "max", "delta2": "max", "delta3": "max",
}

METRIC_UNITS = {
    "rmse": "mm", "mae": "mm", "irmse": "1/km", "imae": "1/km",
    "log_mae": "", "log_rmse": "", "silog": "", "abs_rel": "", "sq_rel": "",
    "delta1": "", "delta2": "", "delta3": "",
}

_DELTA_BASE = 1.25

# Per-pixel quantities summed per image; _finalise turns their means into the metrics.
_SUM_NAMES = ("abs_err", "sq_err", "abs_inv", "sq_inv", "abs_log", "sq_log", "log",
              "abs_rel", "sq_rel", "delta1", "delta2", "delta3")


PNG_SCALE = 256.0  # KITTI depth PNGs: uint16 = metres x 256 (dataloaders.depth_io.DEPTH_SCALE)


def devkit_fill(depth: np.ndarray) -> np.ndarray:
    """The devkit's ``DepthImage::interpolateBackground`` (``devkit/cpp/io_depth.h``) of one H x W map.

    Pixels <= 0 (or non-finite) are holes. Row by row: a hole between two valid pixels takes the
    smaller of those two depths, holes before the first / after the last valid pixel take that
    pixel's depth; then column by column, rows above the first / below the last row with any
    valid pixel take that row's depths. Rows without a valid pixel between valid rows stay holes
    (returned as 0; the devkit would read them as -1 m).
    """
    depth = np.asarray(depth, dtype=np.float64)
    if depth.ndim != 2:
        raise ValueError(f"devkit_fill: depth must be H x W, got shape {depth.shape}")
    valid = np.isfinite(depth) & (depth > 0)
    depth = np.where(valid, depth, 0.0)
    height, width = depth.shape
    columns = np.broadcast_to(np.arange(width), (height, width))
    left = np.maximum.accumulate(np.where(valid, columns, -1), axis=1)  # last valid column at or left of u
    right = np.minimum.accumulate(np.where(valid, columns, width)[:, ::-1], axis=1)[:, ::-1]
    has_left, has_right = left >= 0, right < width
    left_depth = np.take_along_axis(depth, left.clip(0, width - 1), axis=1)
    right_depth = np.take_along_axis(depth, right.clip(0, width - 1), axis=1)
    filled = np.where(valid, depth,
                      np.where(has_left & has_right, np.minimum(left_depth, right_depth),
                               np.where(has_left, left_depth, np.where(has_right, right_depth, 0.0))))
    rows = np.flatnonzero(valid.any(axis=1))
    if rows.size:
        filled[:rows[0]] = filled[rows[0]]
        filled[rows[-1] + 1:] = filled[rows[-1]]
    return filled


def as_devkit_scores(pred):
    """What the KITTI devkit scores for a prediction saved as a depth PNG (``--save-pred``).

    The saved PNG holds ``round(256 d)`` clipped to uint16 (so at most 65535 / 256 = 255.996 m, in
    steps of 1/256 m; non-finite or <= 0 becomes 0 = missing), and the devkit fills the missing
    pixels with ``devkit_fill`` before computing its errors. Scoring this instead of the raw floats
    makes the float metrics equal to the devkit's on the saved files.

    Args:
        pred: predicted depth, metres: H x W, 1 x H x W or N x 1 x H x W (numpy array or torch tensor).
    Returns:
        the same shape and type (a float32 tensor on the input's device, or a float64 array).
    """
    is_tensor = isinstance(pred, torch.Tensor)
    array = pred.detach().float().cpu().numpy() if is_tensor else np.asarray(pred, dtype=np.float64)
    shape = array.shape
    if array.ndim < 2:
        raise ValueError(f"as_devkit_scores: pred must be H x W, 1 x H x W or N x 1 x H x W, got {shape}")
    array = np.where(np.isfinite(array) & (array > 0), array.astype(np.float64), 0.0)
    stored = np.clip(np.round(array * PNG_SCALE), 0, 65535) / PNG_SCALE
    images = stored.reshape(-1, shape[-2], shape[-1])
    out = np.stack([devkit_fill(image) for image in images]).reshape(shape)
    if is_tensor:
        return torch.from_numpy(out.astype(np.float32)).to(pred.device)
    return out


def is_better(metric: str, value: float, reference: float | None) -> bool:
    """True when ``value`` of ``metric`` improves on ``reference`` (None: nothing to beat yet)."""
    if metric not in METRIC_DIRECTION:
        raise ValueError(f"metric: unknown metric '{metric}', expected one of {list(METRIC_DIRECTION)}")
    if reference is None:
        return True
    return value < reference if METRIC_DIRECTION[metric] == "min" else value > reference


def compute_depth_metrics(pred, gt, mask=None) -> dict:
    """Metrics of one image.

    Args:
        pred: predicted depth, H x W or 1 x H x W, metres (numpy array or torch tensor).
        gt: ground-truth depth, same shape, metres, 0 = no ground truth.
        mask: optional region, same shape, bool (or nonzero = inside); only pixels with
            ``gt > 0`` and inside the mask are evaluated.
    Returns:
        dict with ``METRIC_KEYS`` (units in the module docstring) and ``n_pixels``. When no
        pixel is evaluated, ``n_pixels`` is 0 and every metric is None (never NaN).
    """
    pred_t, gt_t, mask_t = _as_batch(pred, gt, mask, single_image=True)
    return _batch_metrics(pred_t, gt_t, mask_t)[0]


class MetricAccumulator:
    """Mean of per-image metrics over a set of images (the devkit's averaging).

    ``add`` evaluates images; ``add_metrics`` takes a dict from ``compute_depth_metrics``.
    Images without any evaluated pixel are not averaged; they are counted in ``n_skipped``.
    """

    def __init__(self) -> None:
        self._sums = {key: 0.0 for key in METRIC_KEYS}
        self._n_pixels = 0
        self.count = 0  # images averaged
        self.n_skipped = 0  # images without a valid GT pixel

    def add(self, pred, gt, mask=None) -> list[dict]:
        """Evaluate a batch (N x 1 x H x W) or one image (H x W or 1 x H x W), metres.

        ``mask`` (optional) has the shape of ``gt``. Returns the per-image metric dicts.
        """
        pred_t, gt_t, mask_t = _as_batch(pred, gt, mask, single_image=False)
        per_image = _batch_metrics(pred_t, gt_t, mask_t)
        for metrics in per_image:
            self.add_metrics(metrics)
        return per_image

    def add_metrics(self, metrics: Mapping) -> None:
        """Add one image's metrics (a dict with ``METRIC_KEYS`` and ``n_pixels``)."""
        if "n_pixels" not in metrics:
            raise ValueError("metrics: missing 'n_pixels' (pass a dict from compute_depth_metrics)")
        if int(metrics["n_pixels"]) == 0:
            self.n_skipped += 1
            return
        missing = [key for key in METRIC_KEYS if key not in metrics]
        if missing:
            raise ValueError(f"metrics: missing keys {missing}")
        values = {key: float(metrics[key]) for key in METRIC_KEYS}
        bad = [key for key, value in values.items() if not math.isfinite(value)]
        if bad:
            raise ValueError(f"metrics: non-finite values for {bad}")
        for key, value in values.items():
            self._sums[key] += value
        self._n_pixels += int(metrics["n_pixels"])
        self.count += 1

    def state_dict(self) -> dict:
        """The sums and counts as plain data (a checkpoint of a partly trained epoch keeps them)."""
        return {"sums": dict(self._sums), "n_pixels": self._n_pixels, "count": self.count,
                "n_skipped": self.n_skipped}

    def load_state_dict(self, state: Mapping) -> None:
        """Continue from what ``state_dict`` returned."""
        self._sums = {key: float(state["sums"].get(key, 0.0)) for key in METRIC_KEYS}
        self._n_pixels, self.count = int(state["n_pixels"]), int(state["count"])
        self.n_skipped = int(state["n_skipped"])

    def mean(self) -> dict:
        """Per-image metrics averaged over the ``count`` images.

        Returns ``METRIC_KEYS`` (None when no image was averaged), ``n_pixels`` (total pixels
        evaluated over those images), ``n_images`` (= count) and ``n_skipped``.
        """
        out = {key: (self._sums[key] / self.count if self.count else None) for key in METRIC_KEYS}
        out["n_pixels"] = self._n_pixels
        out["n_images"] = self.count
        out["n_skipped"] = self.n_skipped
        return out


class TrainingMetrics:
    """The train RMSE and MAE of an epoch (mm, the devkit's mean over images), summed on the predictions' device:
    adding a batch reads nothing back to the host (a GPU synchronisation per step); ``count``, ``mean`` and
    ``state_dict`` read the sums. ``state_dict`` / ``load_state_dict`` speak ``MetricAccumulator``'s format
    (the other metrics 0), so mid-epoch checkpoints of either load into the other."""

    def __init__(self) -> None:
        self._sums = None  # float64 [rmse sum, mae sum, images averaged, images skipped, pixels]
        self._restored = {"rmse": 0.0, "mae": 0.0, "count": 0, "n_skipped": 0, "n_pixels": 0}

    def add(self, pred, gt) -> None:
        """pred, gt: N x 1 x H x W metres (GT 0 = no label), on one device."""
        pred_t, gt_t, valid = _as_batch(pred, gt, None, single_image=False)
        valid = valid.to(torch.float64)
        err = pred_t.to(torch.float64).clamp_min(MIN_PRED_DEPTH) - gt_t.to(torch.float64)
        n_pixels = valid.sum(dim=(1, 2))
        has_gt = n_pixels > 0
        n_safe = n_pixels.clamp_min(1.0)
        rmse = torch.sqrt((err * err * valid).sum(dim=(1, 2)) / n_safe) * 1000.0
        mae = (err.abs() * valid).sum(dim=(1, 2)) / n_safe * 1000.0
        has = has_gt.to(torch.float64)
        batch = torch.stack([(rmse * has).sum(), (mae * has).sum(), has.sum(), (1.0 - has).sum(), n_pixels.sum()])
        self._sums = batch if self._sums is None else self._sums + batch.to(self._sums.device)

    def _read(self) -> dict:
        out = dict(self._restored)
        if self._sums is not None:
            rmse, mae, count, skipped, n_pixels = self._sums.tolist()
            out.update(rmse=out["rmse"] + rmse, mae=out["mae"] + mae, count=out["count"] + int(round(count)),
                       n_skipped=out["n_skipped"] + int(round(skipped)), n_pixels=out["n_pixels"] + int(round(n_pixels)))
        return out

    @property
    def count(self) -> int:
        return self._read()["count"]

    def mean(self) -> dict:
        state = self._read()
        count = state["count"]
        return {"rmse": state["rmse"] / count if count else None, "mae": state["mae"] / count if count else None,
                "n_pixels": state["n_pixels"], "n_images": count, "n_skipped": state["n_skipped"]}

    def state_dict(self) -> dict:
        state = self._read()
        sums = {key: 0.0 for key in METRIC_KEYS}
        sums.update(rmse=state["rmse"], mae=state["mae"])
        return {"sums": sums, "n_pixels": state["n_pixels"], "count": state["count"], "n_skipped": state["n_skipped"]}

    def load_state_dict(self, state: Mapping) -> None:
        self._sums = None
        self._restored = {"rmse": float(state["sums"].get("rmse", 0.0)), "mae": float(state["sums"].get("mae", 0.0)),
                          "count": int(state["count"]), "n_skipped": int(state["n_skipped"]),
                          "n_pixels": int(state["n_pixels"])}


def format_metrics_table(dict_or_rows, keys: Sequence[str] | None = None, *,
                         markdown: bool = False, digits: int = 4) -> str:
    """Render metrics as a text table (or a markdown table), one row per result.

    Args:
        dict_or_rows: one metrics dict; a mapping ``name -> metrics dict``; or a sequence of
            metrics dicts (a ``"name"`` entry names the row) or of ``(name, metrics dict)`` pairs.
        keys: columns to show (default ``METRIC_KEYS`` present in any row, then ``n_pixels``).
        markdown: emit a GitHub markdown table instead of aligned plain text.
        digits: significant digits of the values.
    Returns:
        the table, lines joined by newlines (no trailing newline).
    """
    rows = _table_rows(dict_or_rows)
    if keys is None:
        present = set().union(*(metrics.keys() for _, metrics in rows))
        keys = [key for key in (*METRIC_KEYS, "n_pixels") if key in present]
    header = ["name"] + [_column_title(key) for key in keys]
    body = [[name] + [_format_value(metrics.get(key), digits) for key in keys] for name, metrics in rows]
    if markdown:
        lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] + ["---:"] * len(keys)) + "|"]
        lines += ["| " + " | ".join(row) + " |" for row in body]
        return "\n".join(lines)
    widths = [max(len(row[i]) for row in [header] + body) for i in range(len(header))]
    def render(row):
        return "  ".join([row[0].ljust(widths[0])] + [cell.rjust(w) for cell, w in zip(row[1:], widths[1:])])
    lines = [render(header), "  ".join("-" * w for w in widths)] + [render(row) for row in body]
    return "\n".join(lines)


# --------------------------------------------------------------------------- internals

def _as_tensor(x, name: str) -> torch.Tensor:
    if isinstance(x, torch.Tensor):
        return x.detach()
    try:
        return torch.from_numpy(np.ascontiguousarray(x))
    except (TypeError, ValueError) as exc:
        raise TypeError(f"{name}: expected a numpy array or torch tensor, got {type(x).__name__}: {exc}") from None


def _as_batch(pred, gt, mask, *, single_image: bool):
    """Bring inputs to N x H x W (pred, gt: float as given; valid: bool) on gt's device."""
    gt_t = _as_tensor(gt, "gt")
    pred_t = _as_tensor(pred, "pred")
    if tuple(pred_t.shape) != tuple(gt_t.shape):
        raise ValueError(f"pred: shape {tuple(pred_t.shape)} differs from gt's {tuple(gt_t.shape)}")
    shape = tuple(gt_t.shape)
    if len(shape) == 2:
        n_batch = 1
    elif len(shape) == 3 and shape[0] == 1:
        n_batch = 1
    elif len(shape) == 4 and shape[1] == 1 and not single_image:
        n_batch = shape[0]
    else:
        expected = "H x W or 1 x H x W" if single_image else "N x 1 x H x W, 1 x H x W or H x W"
        hint = " (use MetricAccumulator.add for batches)" if single_image and len(shape) == 4 else ""
        raise ValueError(f"gt: shape {shape} is not {expected}{hint}")
    height, width = shape[-2], shape[-1]
    gt_t = gt_t.reshape(n_batch, height, width)
    pred_t = pred_t.to(gt_t.device).reshape(n_batch, height, width)
    valid = gt_t > 0
    if mask is not None:
        mask_t = _as_tensor(mask, "mask")
        if tuple(mask_t.shape) != shape:
            raise ValueError(f"mask: shape {tuple(mask_t.shape)} differs from gt's {shape}")
        valid = valid & (mask_t.to(gt_t.device) != 0).reshape(n_batch, height, width)
    return pred_t, gt_t, valid


def _batch_metrics(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor) -> list[dict]:
    """pred, gt: N x H x W metres; valid: N x H x W bool. Returns N metric dicts."""
    sums = []
    for pred_i, gt_i, valid_i in zip(pred, gt, valid):
        # Only the valid pixels (about 20 % of a KITTI crop) are converted and evaluated.
        sums.append(_pixel_sums(pred_i[valid_i].to(torch.float64), gt_i[valid_i].to(torch.float64)))
    sums_list = torch.stack(sums).cpu().tolist()  # one device sync per batch
    n_pixels = valid.sum(dim=(1, 2)).cpu().tolist()
    return [_finalise(dict(zip(_SUM_NAMES, row)), int(n)) for row, n in zip(sums_list, n_pixels)]


def _pixel_sums(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """pred, gt: M float64 metres at the evaluated pixels. Returns the len(_SUM_NAMES) sums."""
    if not bool(torch.isfinite(gt).all()):
        raise ValueError("gt: non-finite depth at valid pixels")
    if not bool(torch.isfinite(pred).all()):
        raise ValueError("pred: non-finite depth (NaN/inf) at pixels with ground truth")
    pred = pred.clamp_min(MIN_PRED_DEPTH)
    err = pred - gt
    abs_err = err.abs()
    sq_err = err * err
    inv_err = (1.0 / gt - 1.0 / pred) * 1000.0  # 1/m -> 1/km
    log_err = torch.log(gt) - torch.log(pred)
    ratio = torch.maximum(pred / gt, gt / pred)
    per_pixel = {
        "abs_err": abs_err, "sq_err": sq_err,
        "abs_inv": inv_err.abs(), "sq_inv": inv_err * inv_err,
        "abs_log": log_err.abs(), "sq_log": log_err * log_err, "log": log_err,
        "abs_rel": abs_err / gt, "sq_rel": sq_err / (gt * gt),
        "delta1": ratio < _DELTA_BASE,
        "delta2": ratio < _DELTA_BASE ** 2,
        "delta3": ratio < _DELTA_BASE ** 3,
    }
    return torch.stack([per_pixel[name].to(torch.float64) for name in _SUM_NAMES]).sum(dim=1)


def _finalise(sums: dict, n_pixels: int) -> dict:
    """Per-image sums of per-pixel quantities -> metric dict (mm, 1/km, fractions)."""
    if n_pixels == 0:
        out = {key: None for key in METRIC_KEYS}
        out["n_pixels"] = 0
        return out
    mean = {name: value / n_pixels for name, value in sums.items()}
    # mean(e^2) - mean(e)^2 can round to a tiny negative number when e is constant.
    log_variance = max(mean["sq_log"] - mean["log"] ** 2, 0.0)
    return {
        "rmse": math.sqrt(mean["sq_err"]) * 1000.0,
        "mae": mean["abs_err"] * 1000.0,
        "irmse": math.sqrt(mean["sq_inv"]),
        "imae": mean["abs_inv"],
        "log_mae": mean["abs_log"],
        "log_rmse": math.sqrt(mean["sq_log"]),
        "silog": math.sqrt(log_variance),
        "abs_rel": mean["abs_rel"],
        "sq_rel": mean["sq_rel"],
        "delta1": mean["delta1"],
        "delta2": mean["delta2"],
        "delta3": mean["delta3"],
        "n_pixels": n_pixels,
    }


def _table_rows(dict_or_rows) -> list[tuple[str, Mapping]]:
    """Normalise the inputs of format_metrics_table to [(row name, metrics dict)]."""
    if isinstance(dict_or_rows, Mapping):
        if dict_or_rows and all(isinstance(v, Mapping) for v in dict_or_rows.values()):
            return [(str(name), metrics) for name, metrics in dict_or_rows.items()]
        return [(str(dict_or_rows.get("name", "")), dict_or_rows)]
    if isinstance(dict_or_rows, Sequence) and not isinstance(dict_or_rows, str):
        rows = []
        for index, row in enumerate(dict_or_rows):
            if isinstance(row, Mapping):
                rows.append((str(row.get("name", index)), row))
            elif isinstance(row, Sequence) and len(row) == 2 and isinstance(row[1], Mapping):
                rows.append((str(row[0]), row[1]))
            else:
                raise TypeError(f"dict_or_rows: row {index} is neither a metrics dict nor a (name, dict) pair")
        if not rows:
            raise ValueError("dict_or_rows: no rows to format")
        return rows
    raise TypeError(f"dict_or_rows: expected a dict or a sequence of rows, got {type(dict_or_rows).__name__}")


def _column_title(key: str) -> str:
    unit = METRIC_UNITS.get(key, "")
    return f"{key} [{unit}]" if unit else key


def _format_value(value, digits: int) -> str:
    if value is None:
        return "-"
    if isinstance(value, (bool, np.bool_)):
        return str(bool(value))
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        # ``digits`` significant digits; values of ``digits`` or more integer digits are rounded to an
        # integer (14701.7 -> 14702), as their neighbours in the column are
        return f"{float(value):.{digits}g}" if abs(value) < 10 ** digits else f"{float(value):.0f}"
    return str(value)
