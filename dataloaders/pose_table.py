"""Pose tables: every PnP pose of a drive and camera precomputed in one file (``scripts/precompute_poses.py``).

Why: the per-pair pose cache (``PoseCache``) fills only as training meets pairs, and the paper's
random nearby frame among 6 makes the first epochs meet mostly new pairs, so they wait on PnP.
A table holds every (training frame, nearby frame) pair of a drive and camera, computed up front
with the features of each frame detected once and reused for all of its pairs
(``PoseEstimator.frame_features`` / ``estimate_from_features``: the very computation of
``PoseEstimator.estimate``, so the poses equal the per-pair path's).

Layout: ``<pose cache>/tables/<drive>__<camera>__<method>[__<sparsify tag>].jsonl``, JSON lines:
  line 1   header ``{"format": "sparse2dense pose table", "version", "drive", "camera", "method",
           "sparsify", "estimator": PoseEstimator.settings()}``
  then     one pair per line ``{"key", "T": 16 floats (row-major T_{cur->near}, metres), "success",
           "n_matches", "n_inliers", "reason", "static"}``; ``key`` is the pair's pose-cache key
           (``FrameDataset.pair_key``). Floats are written with ``repr``, so a pose reads back bit-exact.
           ``static``: whether the loader's static-pair rule, with the settings of the precompute
           run, called the pair static (for the summary only: the loader decides again each time).
The file only grows (``PoseTableWriter``): a killed run leaves at most a partial last line, which
the next run cuts off before it continues with the pairs not yet in the table.

The loader (``FrameDataset``) looks a pair up in ``PoseTables`` first; a table made with other
estimator settings is ignored, and a pair missing from the tables falls back to the per-pair cache
and on-the-fly PnP, which it says once (per loader process).

Precompute (``plan_chunks``, ``compute_chunk``): the samples of each drive and camera, sorted by
frame, are cut into chunks of consecutive frames; a chunk detects each of its frames' features
once (plus the nearby frames just outside it) and solves all of its pairs.
"""
from __future__ import annotations

import json
import os
import sys
import warnings
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable

import numpy as np

from dataloaders.depth_io import create_temp_beside
from dataloaders.pose_estimator import PoseResult

TABLE_FORMAT = "sparse2dense pose table"
TABLE_VERSION = 1
TABLE_DIR = "tables"
TABLE_SUFFIX = ".jsonl"


def table_name(drive: str, camera: str, method: str, sparsify_tag: str | None = None) -> str:
    """File name of the table of (drive, camera) for ``method`` (and a ``--sparsify`` tag)."""
    parts = [str(drive), str(camera), str(method)] + ([sparsify_tag] if sparsify_tag else [])
    return "__".join(parts) + TABLE_SUFFIX


def table_header(drive: str, camera: str, method: str, sparsify_tag: str | None, settings: dict) -> dict:
    return {"format": TABLE_FORMAT, "version": TABLE_VERSION, "drive": str(drive), "camera": str(camera),
            "method": str(method), "sparsify": sparsify_tag, "estimator": dict(settings)}


def result_row(key: str, result: PoseResult, static: bool | None = None) -> dict:
    """The table line of one pair (JSON-able; floats round-trip exactly)."""
    row = {"key": key, "T": [float(v) for v in np.asarray(result.T, dtype=np.float64).reshape(16)],
           "success": bool(result.success), "n_matches": int(result.n_matches),
           "n_inliers": int(result.n_inliers), "reason": str(result.reason)}
    if static is not None:
        row["static"] = bool(static)
    return row


def row_result(row: dict) -> PoseResult:
    return PoseResult(T=np.array(row["T"], dtype=np.float64).reshape(4, 4), success=bool(row["success"]),
                      n_matches=int(row["n_matches"]), n_inliers=int(row["n_inliers"]), reason=str(row["reason"]))


def read_table_lines(path: Path) -> tuple[dict | None, list[dict], int, int]:
    """(header or None, rows, bytes up to the end of the last complete line, lines skipped) of a table file.

    A partial last line (a killed writer) is left out; an unreadable complete line, or one whose pose
    is not finite (as ``PoseCache.get``: a NaN pose would silently void the photometric loss), is
    skipped with a warning: its pair then counts as missing (recomputed).
    """
    data = path.read_bytes()
    complete = data.rfind(b"\n") + 1
    lines = data[:complete].splitlines()
    if not lines:
        return None, [], 0, 0
    try:
        header = json.loads(lines[0])
    except ValueError:
        header = None
    if not isinstance(header, dict) or header.get("format") != TABLE_FORMAT:
        raise ValueError(f"{path} is not a pose table (first line is not its header)")
    rows, skipped = [], 0
    for number, line in enumerate(lines[1:], start=2):
        try:
            row = json.loads(line)
            if not np.all(np.isfinite(row_result(row).T)):
                raise ValueError("non-finite pose")
        except (ValueError, KeyError, TypeError) as exc:
            warnings.warn(f"{path}: skipping unreadable line {number} ({exc})")
            skipped += 1
            continue
        rows.append(row)
    return header, rows, complete, skipped


def same_settings(header: dict, expected: dict) -> bool:
    """A table header matches what a reader / writer expects (format version, names, estimator)."""
    keys = ("version", "drive", "camera", "method", "sparsify", "estimator")
    return all(json.dumps(header.get(k), sort_keys=True) == json.dumps(expected.get(k), sort_keys=True) for k in keys)


# ----------------------------------------------------------------------------------------------
# Writing (precompute)
# ----------------------------------------------------------------------------------------------
class PoseTableWriter:
    """The append-only table file of one drive and camera; resumes what a previous run left.

    Args:
        path: the table file (created with ``header`` when absent).
        header: ``table_header(...)``; an existing file with another header is an error (its poses
            were made with other settings).
    Attributes:
        rows: key -> row of every pair already in the table (earlier runs and this one).
    """

    def __init__(self, path: str | os.PathLike, header: dict):
        self.path = Path(path)
        self.header = header
        self.rows: dict[str, dict] = {}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.is_file():
            old_header, rows, complete, skipped = read_table_lines(self.path)
            if old_header is None:  # killed before its header line was complete
                self.path.unlink()
            elif not same_settings(old_header, header):
                raise ValueError(f"pose table {self.path} was made with other settings "
                                 f"({old_header.get('method')}, estimator {old_header.get('estimator')}); "
                                 "delete it to recompute it with these")
            else:
                self.rows = {row["key"]: row for row in rows}
                if skipped:  # rewrite without the bad lines, so readers stop warning about them
                    self._rewrite(list(self.rows.values()))
                elif complete < self.path.stat().st_size:  # cut a partial last line before appending
                    with open(self.path, "r+b") as handle:
                        handle.truncate(complete)
        if not self.path.is_file():
            self._rewrite([])

    def _rewrite(self, rows: list[dict]) -> None:
        """The file as the header and ``rows``, atomically (temporary file + rename)."""
        fd, tmp_name = create_temp_beside(self.path)
        try:
            with os.fdopen(fd, "w") as handle:
                handle.write(json.dumps(self.header, sort_keys=True) + "\n")
                handle.write("".join(json.dumps(row) + "\n" for row in rows))
            os.replace(tmp_name, self.path)
        except BaseException:
            if os.path.exists(tmp_name):
                os.unlink(tmp_name)
            raise

    def __contains__(self, key: str) -> bool:
        return key in self.rows

    def append(self, results: Iterable[tuple]) -> int:
        """Add pairs (key, PoseResult[, static]) to the file (flushed); returns how many were written."""
        rows = [result_row(*entry) for entry in results]
        if rows:
            with open(self.path, "a") as handle:
                handle.write("".join(json.dumps(row) + "\n" for row in rows))
            self.rows.update((row["key"], row) for row in rows)
        return len(rows)


# ----------------------------------------------------------------------------------------------
# Reading (loader)
# ----------------------------------------------------------------------------------------------
class LoadedTable:
    """One table in memory: key -> index, poses as one (n, 4, 4) float64 array."""

    def __init__(self, rows: list[dict]):
        self.index = {row["key"]: i for i, row in enumerate(rows)}  # a key written twice: the last wins
        self.T = np.array([row["T"] for row in rows], dtype=np.float64).reshape(-1, 4, 4)
        self.success = np.array([bool(row["success"]) for row in rows], dtype=bool)
        self.counts = np.array([(int(row["n_matches"]), int(row["n_inliers"])) for row in rows],
                               dtype=np.int64).reshape(-1, 2)
        self.reasons = [sys.intern(str(row["reason"])) for row in rows]

    def __len__(self) -> int:
        return len(self.index)

    def get(self, key: str) -> PoseResult | None:
        i = self.index.get(key)
        if i is None:
            return None
        return PoseResult(T=self.T[i].copy(), success=bool(self.success[i]), n_matches=int(self.counts[i, 0]),
                          n_inliers=int(self.counts[i, 1]), reason=self.reasons[i])


class PoseTables:
    """The loader's view of ``<cache_dir>/tables``: tables loaded on first use, per process.

    Args:
        cache_dir: the pose cache folder (tables live in its ``tables/``).
        method, sparsify_tag: which tables (file names) this loader reads.
        settings: the loader's ``PoseEstimator.settings()``; a table made with others is ignored
            (with a warning), as its poses are not the ones this loader would compute.
    """

    def __init__(self, cache_dir: str | os.PathLike, method: str, sparsify_tag: str | None, settings: dict):
        self.folder = Path(cache_dir) / TABLE_DIR
        self.method, self.sparsify_tag, self.settings = method, sparsify_tag, dict(settings)
        self._present: bool | None = None
        self._tables: dict[tuple[str, str], LoadedTable | None] = {}
        self.warned_missing = False
        self.n_hits = self.n_misses = 0

    def __getstate__(self):  # DataLoader workers load the tables they need themselves
        state = self.__dict__.copy()
        state["_tables"], state["_present"] = {}, None
        return state

    def path(self, drive: str, camera: str) -> Path:
        return self.folder / table_name(drive, camera, self.method, self.sparsify_tag)

    def table(self, drive: str, camera: str) -> LoadedTable | None:
        """The table of (drive, camera), or None (no file, or made with other settings)."""
        key = (str(drive), str(camera))
        if key not in self._tables:
            self._tables[key] = self._load(*key)
        return self._tables[key]

    def _load(self, drive: str, camera: str) -> LoadedTable | None:
        path = self.path(drive, camera)
        if not path.is_file():
            return None
        try:
            header, rows, _, _ = read_table_lines(path)
        except (OSError, ValueError) as exc:
            warnings.warn(f"ignoring pose table {path}: {exc}")
            return None
        expected = table_header(drive, camera, self.method, self.sparsify_tag, self.settings)
        if header is None or not same_settings(header, expected):
            warnings.warn(f"ignoring pose table {path}: made with other PnP settings than this loader's "
                          f"({None if header is None else header.get('estimator')} vs {self.settings})")
            return None
        return LoadedTable(rows)

    def lookup(self, drive: str | None, camera: str | None, key: str) -> PoseResult | None:
        """The tabled pose of the pair ``key`` of (drive, camera), or None.

        Without a ``tables`` folder (nothing precomputed) this is silent; otherwise the first miss
        is reported once: the pair is then computed on the fly (and kept in the per-pair cache).
        """
        if self._present is None:
            self._present = self.folder.is_dir()
        if not self._present or drive is None or camera is None:
            return None
        table = self.table(drive, camera)
        result = None if table is None else table.get(key)
        if result is not None:
            self.n_hits += 1
            return result
        self.n_misses += 1
        if not self.warned_missing:
            self.warned_missing = True
            where = self.path(drive, camera)
            why = "has no entry for" if table is not None else "is absent or unusable, needed by"
            warnings.warn(f"pose table {where} {why} pair {key}: computing the missing poses with PnP on the fly "
                          "(reported once; run scripts/precompute_poses.py to complete the tables)", stacklevel=2)
        return None


# ----------------------------------------------------------------------------------------------
# Precompute: chunks of consecutive frames, features detected once per frame
# ----------------------------------------------------------------------------------------------
@dataclass
class Chunk:
    """Consecutive samples of one drive and camera and, for each, the nearby frames still to solve."""
    drive: str
    camera: str
    items: list[tuple[int, tuple[int, ...]]]  # (sample index, nearby frames)

    @property
    def n_pairs(self) -> int:
        return sum(len(nears) for _, nears in self.items)


def group_samples(dataset) -> "OrderedDict[tuple[str, str], list[int]]":
    """Sample indices of each (drive, camera), sorted by frame."""
    groups: OrderedDict[tuple[str, str], list[int]] = OrderedDict()
    for index, record in enumerate(dataset.samples):
        groups.setdefault((str(record.drive), str(record.camera)), []).append(index)
    for indices in groups.values():
        indices.sort(key=lambda i: dataset.samples[i].frame)
    return groups


def plan_chunks(dataset, indices: list[int], done: set[str] | dict, chunk_frames: int) -> list[Chunk]:
    """Chunks of at most ``chunk_frames`` consecutive samples (of one drive and camera, ``indices``
    sorted by frame) with the pairs not in ``done`` (keys)."""
    if chunk_frames < 1:
        raise ValueError(f"chunk_frames must be >= 1, got {chunk_frames}")
    items = []
    for index in indices:
        record = dataset.samples[index]
        nears = tuple(n for n in record.near_frames if dataset.pair_key(record, n) not in done)
        if nears:
            items.append((index, nears))
    if not items:
        return []
    first = dataset.samples[items[0][0]]
    return [Chunk(str(first.drive), str(first.camera), items[start:start + chunk_frames])
            for start in range(0, len(items), chunk_frames)]


def is_static(dataset, result: PoseResult, depth: np.ndarray, K: np.ndarray) -> bool:
    """The loader's static-pair rule (``FrameDataset.is_static_pair`` where it exists, else its
    translation threshold) for a successful pose; False for a failed one."""
    if not result.success:
        return False
    rule = getattr(dataset, "is_static_pair", None)
    if rule is not None:
        return bool(rule(np.asarray(result.T, dtype=np.float64), depth, K))
    return float(np.linalg.norm(np.asarray(result.T)[:3, 3])) < float(dataset.config.static_translation_m)


def compute_chunk(dataset, estimator, chunk: Chunk) -> tuple[list[tuple[str, PoseResult, bool]], dict[str, Any]]:
    """Poses of every pair of ``chunk``, each frame's features detected once.

    A sample's RGB and depth come from the dataset exactly as ``__getitem__`` reads them (after
    ``--sparsify``), its nearby images from ``record.near_rgb_path``; the features of the last few
    frames are kept (a nearby frame is at most ``near_window`` away), so each frame of the chunk is
    detected once, and the current frames are lifted to 3D once.

    Returns:
        ([(pair key, PoseResult, static pair)], {"n_detections", "n_pairs"}).
    """
    from dataloaders.depth_io import read_rgb
    from dataloaders.kitti_loader import check_sizes_agree
    keep = 2 * int(dataset.config.near_window) + 2
    features: OrderedDict[str, Any] = OrderedDict()  # image path -> FrameFeatures (no depth needed)
    n_detections = 0
    results = []
    for index, nears in chunk.items:
        record = dataset.samples[index]
        K = np.asarray(record.K, dtype=np.float64)
        arrays = dataset._sparsify_input(record, dataset._load_arrays(record), K)
        seen = features.get(str(Path(record.rgb_path)))  # detected earlier as a nearby frame
        if seen is not None and tuple(seen.image_hw) == tuple(arrays["rgb"].shape[:2]):
            cur = estimator.lift_features(seen, arrays["d"], K, name=str(record.rgb_path))
        else:
            cur = estimator.frame_features(arrays["rgb"], arrays["d"], K, name=str(record.rgb_path))
            n_detections += 1
        features[str(Path(record.rgb_path))] = cur  # serves as a nearby frame of the next samples too
        features.move_to_end(str(Path(record.rgb_path)))
        for near_frame in nears:
            path = record.near_rgb_path(near_frame)
            near = features.get(str(Path(path)))
            if near is None:
                rgb_near = read_rgb(path)
                check_sizes_agree({"rgb": arrays["rgb"], "rgb_near": rgb_near},
                                  {"rgb": record.rgb_path, "rgb_near": path})
                near = estimator.frame_features(rgb_near, name=str(path))
                n_detections += 1
                features[str(Path(path))] = near
            elif tuple(near.image_hw) != tuple(arrays["rgb"].shape[:2]):
                check_sizes_agree({"rgb": arrays["rgb"], "rgb_near": np.empty(near.image_hw)},
                                  {"rgb": record.rgb_path, "rgb_near": path})
            features.move_to_end(str(Path(path)))
            result = estimator.estimate_from_features(cur, near)
            results.append((dataset.pair_key(record, near_frame), result, is_static(dataset, result, arrays["d"], K)))
        while len(features) > keep:
            features.popitem(last=False)
    return results, {"n_detections": n_detections, "n_pairs": len(results)}


# ----------------------------------------------------------------------------------------------
# Precompute: every pair of a dataset into its tables
# ----------------------------------------------------------------------------------------------
_WORKER: dict[str, Any] = {}


def _init_worker(dataset, estimator) -> None:
    """Pool worker set-up: one OpenCV thread per process (the pool provides the parallelism)."""
    import cv2
    cv2.setNumThreads(1)
    try:
        import torch
        torch.set_num_threads(1)
    except ImportError:  # pragma: no cover - torch is a dependency of the loaders
        pass
    _WORKER.update(dataset=dataset, estimator=estimator)


def _timed_chunk(dataset, estimator, chunk: Chunk) -> tuple[Chunk, list, dict]:
    import time
    start = time.process_time()
    results, stats = compute_chunk(dataset, estimator, chunk)
    stats["cpu_s"] = time.process_time() - start
    return chunk, results, stats


def _worker_chunk(chunk: Chunk) -> tuple[Chunk, list, dict]:
    return _timed_chunk(_WORKER["dataset"], _WORKER["estimator"], chunk)


def _table_lock(folder: Path):
    """An exclusive lock on ``folder`` (one precompute at a time writes its tables), or ValueError."""
    import fcntl
    handle = open(folder / ".lock", "w")
    try:
        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        handle.close()
        raise ValueError(f"another precompute_poses.py is writing the pose tables in {folder}") from None
    return handle


def precompute_tables(dataset, workers: int = 1, chunk_frames: int = 32, progress: bool = True,
                      log=print) -> dict[str, Any]:
    """Every (sample, nearby frame) pair of ``dataset`` into the pose tables of its pose cache folder.

    Pairs already in the tables (an earlier, possibly killed, run) are skipped. ``workers`` > 1 runs
    the chunks in a process pool (one OpenCV thread each); 1 runs them in this process.

    Args:
        dataset: a ``FrameDataset`` with ``with_near`` and ``pose_cache_dir`` set.
        workers: processes; chunk_frames: consecutive samples per task (features are detected once per
            chunk: a larger chunk re-detects fewer of the nearby frames at its edges).
        progress: a tqdm bar over the pairs.
    Returns:
        summary: pairs, computed now, already tabled, success rate and static pairs (of all the
        dataset's pairs), pairs/s and CPU s per pair of this run, detections per computed pair, ...
    """
    import multiprocessing
    import time
    from tqdm import tqdm
    config = dataset.config
    if not config.with_near or config.pose_cache_dir is None:
        raise ValueError("precompute needs a dataset with with_near=True and a pose_cache_dir")
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    estimator = dataset._get_pose_estimator()
    if not hasattr(estimator, "settings"):
        raise ValueError(f"the dataset's pose estimator {type(estimator).__name__} is not a PoseEstimator")
    tag = dataset.sparsify_tag
    folder = Path(config.pose_cache_dir) / TABLE_DIR
    folder.mkdir(parents=True, exist_ok=True)
    lock = _table_lock(folder)
    try:
        writers: dict[tuple[str, str], PoseTableWriter] = {}
        chunks: list[Chunk] = []
        keys: list[tuple[tuple[str, str], str]] = []
        for group, indices in group_samples(dataset).items():
            header = table_header(*group, config.pose_method, tag, estimator.settings())
            writer = writers[group] = PoseTableWriter(folder / table_name(*group, config.pose_method, tag), header)
            keys += [(group, dataset.pair_key(dataset.samples[i], n)) for i in indices
                     for n in dataset.samples[i].near_frames]
            chunks += plan_chunks(dataset, indices, writer.rows, chunk_frames)
        n_todo = sum(chunk.n_pairs for chunk in chunks)
        log(f"{len(keys)} pairs in {len(writers)} tables ({folder}); {len(keys) - n_todo} already there, "
            f"{n_todo} to compute in {len(chunks)} chunks with {workers} worker(s)")
        stats = {"n_detections": 0, "n_pairs": 0, "cpu_s": 0.0}
        start = time.perf_counter()
        bar = tqdm(total=len(keys), initial=len(keys) - n_todo, unit="pair", disable=not progress,
                   dynamic_ncols=True, desc="poses")

        def record(chunk: Chunk, results: list, chunk_stats: dict) -> None:
            writers[(chunk.drive, chunk.camera)].append(results)
            for name in stats:
                stats[name] += chunk_stats[name]
            bar.update(len(results))

        try:
            if workers == 1 or len(chunks) <= 1:
                for chunk in chunks:
                    record(*_timed_chunk(dataset, estimator, chunk))
            else:
                # spawn, not fork: a forked child inherits OpenCV's and OpenMP's thread pools half-alive and
                # can deadlock in its first parallel call (seen as a hang of the worker test under load)
                with multiprocessing.get_context("spawn").Pool(min(workers, len(chunks)), initializer=_init_worker,
                                                        initargs=(dataset, estimator)) as pool:
                    for done in pool.imap_unordered(_worker_chunk, chunks):
                        record(*done)
        finally:
            bar.close()
        seconds = time.perf_counter() - start
    finally:
        lock.close()
    rows = [writers[group].rows.get(key) for group, key in keys]
    ok = [row for row in rows if row is not None and row["success"]]
    static = sum(1 for row in ok if row.get("static"))
    computed = stats["n_pairs"]
    return {"table_dir": str(folder), "tables": len(writers), "pairs": len(keys),
            "already_tabled": len(keys) - n_todo, "computed": computed,
            "missing": sum(1 for row in rows if row is None),
            "success_rate": len(ok) / len(keys) if keys else float("nan"),
            "failed_pairs": sum(1 for row in rows if row is not None and not row["success"]),
            "static_pairs": static, "static_rule": {"static_translation_m": config.static_translation_m,
                                                    "static_parallax_px": getattr(config, "static_parallax_px", None)},
            "seconds": seconds, "pairs_per_s": computed / seconds if computed and seconds > 0 else float("nan"),
            "cpu_s_per_pair": stats["cpu_s"] / computed if computed else float("nan"),
            "detections_per_pair": stats["n_detections"] / computed if computed else float("nan"),
            "workers": workers, "chunk_frames": chunk_frames, "method": config.pose_method,
            "near_window": config.near_window, "sparsify": tag}
