"""Utilities of the jobs: run folders, CSV logs, checkpoints, RNG states, distributed setup,
TensorBoard (pictures and point clouds: ``visualize.py``).

Checkpoints hold only tensors and plain Python data, so ``torch.load(path, weights_only=True)``
reads them; ``load_checkpoint`` first checks the archive's CRCs (``torch.load`` does not). Every
file here is written atomically (uniquely named temporary file in the same folder, fsync,
``os.replace``), so a process killed at any moment leaves either the old or the new file; a write
that fails (full disk, read-only folder) raises ``WriteError``, one line naming the file and the
cause. ``RunLock`` keeps a second process out of a run folder.
"""
from __future__ import annotations

import contextlib
import csv
import datetime
import errno
import fcntl
import io
import json
import math
import os
import random
import re
import signal
import socket
import tempfile
import threading
import time
import warnings
import weakref
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Mapping

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import Dataset, DistributedSampler

from dataloaders.depth_io import create_temp_beside


CHECKPOINT_FORMAT = "sparse2dense-checkpoint-v1"


# ============================================================================ files and JSON

class WriteError(OSError):
    """A file of a run (checkpoint, log, image) could not be written: full disk, read-only folder.
    The message names the file and the cause in one line; the file's previous content is intact."""


def write_failure(path: str | os.PathLike, exc: BaseException, what: str = "write") -> WriteError:
    """A ``WriteError`` "cannot write PATH: CAUSE"; the cause is the OSError in ``exc``'s chain when there
    is one (torch.save reports a full disk as a RuntimeError raised from it)."""
    cause, seen = exc, set()
    while cause is not None and id(cause) not in seen and not (isinstance(cause, OSError) and cause.errno):
        seen.add(id(cause))
        cause = cause.__cause__ or cause.__context__
    if isinstance(cause, OSError) and cause.errno:
        reason = cause.strerror or os.strerror(cause.errno)
    else:
        reason = next((line.strip() for line in str(exc).splitlines() if line.strip()), type(exc).__name__)
    error = WriteError(f"cannot {what} {path}: {reason}")
    if isinstance(cause, OSError):
        error.errno = cause.errno
    return error


def atomic_write(path: str | os.PathLike, write: Callable[[io.BufferedWriter], None]) -> Path:
    """Call ``write(binary file)`` on a temporary file next to ``path``, fsync it, rename onto ``path``.

    The temporary file has a unique name (``.NAME.<random>.tmp``), so concurrent writers never share
    one. Any failure (full disk, read-only folder) raises ``WriteError`` and leaves ``path`` as it was.
    """
    path = Path(path)
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = create_temp_beside(path)
        with open(fd, "wb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except WriteError:
        raise
    except (OSError, RuntimeError) as exc:  # torch.save: RuntimeError "[enforce fail ...]" from the OSError
        raise write_failure(path, exc) from exc
    finally:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)
    return path


def check_writable(folder: str | os.PathLike) -> None:
    """Create ``folder`` if needed and write (and drop) a temporary file in it: ``WriteError`` naming the
    folder when it is read-only or full, before any long work."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder, prefix=".write_check."):
            pass
    except OSError as exc:
        raise write_failure(folder, exc, "write in") from None


def one_line(exc: BaseException) -> str:
    """The message of ``exc`` in one line; for an error re-raised from a DataLoader worker (whose message
    is the worker's whole traceback) the original error's last line."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    if not lines:
        return type(exc).__name__
    if len(lines) > 1 and "DataLoader worker" in lines[0]:
        last = lines[-1]
        name, _, message = last.partition(": ")
        return message if message and name.replace(".", "").replace("_", "").isalnum() else last
    return lines[0]


def main_command(*args: str | os.PathLike) -> str:
    """``main.py ARGS`` as the user can paste it: the interpreter that runs this process (a virtualenv's, not
    a bare ``python``) and main.py, each relative to the working directory where they lie below it."""
    import shlex
    import sys

    def shown(path: str | os.PathLike) -> str:
        path = os.path.abspath(path)
        relative = os.path.relpath(path)
        return relative if not relative.startswith("..") else path

    main_py = Path(__file__).resolve().parent / "main.py"
    words = [shown(sys.executable) if sys.executable else "python", shown(main_py), *map(str, args)]
    return shlex.join(words)


def one_line_warning(message, category, filename, lineno, line=None) -> str:
    """``warnings.formatwarning`` without the source line of the call (the default prints it after the
    message): ``file:line: Category: message``."""
    return f"{filename}:{lineno}: {category.__name__}: {message}\n"


def check_output_file(path: str | os.PathLike, option: str) -> None:
    """A file that will be written after long work: ``WriteError`` naming ``option`` now if ``path`` is a
    folder or its folder cannot be written (it is created if needed)."""
    path = Path(path)
    if path.is_dir():
        raise WriteError(f"{option} {path} is a folder; give a file name")
    check_writable(path.parent)


TEMP_FILE_PATTERNS = (".*.tmp", "images/.*.tmp.png")


def remove_stale_temp_files(folder: str | os.PathLike) -> list[Path]:
    """Delete the temporary files ``atomic_write`` (and the image writers) leave behind when their process
    is killed mid-write. Call it only while holding the folder's ``RunLock``."""
    removed = []
    for pattern in TEMP_FILE_PATTERNS:
        for path in Path(folder).glob(pattern):
            try:
                if path.is_file():
                    path.unlink()
                    removed.append(path)
            except OSError:  # read-only folder: the next write there reports it
                continue
    return removed


class RunFolderBusy(RuntimeError):
    """Another process holds the run folder's lock."""


class RunLock:
    """Exclusive lock of a run folder (``RUN/.lock``, ``flock``): one training process per run folder.

    The kernel drops the lock when the process ends, however it ends (kill -9 included), so a lock is
    never stale. Forked children (DataLoader workers) close their inherited copy at once
    (``_drop_inherited_locks``), so a worker outliving its trainer never keeps the folder locked. The
    file holds the owner ("process PID on HOST") for the message of the refused one.
    """

    NAME = ".lock"

    def __init__(self, folder: str | os.PathLike):
        self.folder = Path(folder)
        self._fd: int | None = None
        path = self.folder / self.NAME
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
        except OSError as exc:
            raise write_failure(path, exc, "create the lock file") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            owner = os.pread(fd, 200, 0).decode("utf-8", errors="replace").strip() or "another process"
            os.close(fd)
            raise RunFolderBusy(f"run folder {self.folder} is in use by {owner} (a training or --resume of this "
                                "run); wait until it ends, or stop it") from None
        except OSError as exc:
            if exc.errno not in (errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOTSUP, errno.EINVAL):
                os.close(fd)
                raise write_failure(path, exc, "lock") from None
            warnings.warn(  # a file system without flock (some network mounts): run, but unguarded
                f"cannot lock the run folder {self.folder} ({exc.strerror}): a second process on it "
                "would not be stopped")
        try:
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"process {os.getpid()} on {socket.gethostname()}\n".encode(), 0)
        except OSError:  # a full disk: the lock holds all the same, only the owner line is missing
            pass
        self._fd = fd
        _HELD_LOCKS.add(self)

    def release(self) -> None:
        """Drop the lock (the file stays: removing it would race with a process opening it)."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
        _HELD_LOCKS.discard(self)

    def __del__(self):
        with contextlib.suppress(Exception):  # at interpreter exit the module may be half torn down
            self.release()


_HELD_LOCKS: "weakref.WeakSet[RunLock]" = weakref.WeakSet()


def _drop_inherited_locks() -> None:
    """In a forked child: close the copies of the parent's lock files (the parent keeps its locks)."""
    for lock in list(_HELD_LOCKS):
        if lock._fd is not None:
            with contextlib.suppress(OSError):
                os.close(lock._fd)
            lock._fd = None
    _HELD_LOCKS.clear()


os.register_at_fork(after_in_child=_drop_inherited_locks)


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    return atomic_write(path, lambda handle: handle.write(text.encode("utf-8")))


def to_jsonable(value: Any) -> Any:
    """Paths -> str, tuples -> lists, numpy/torch scalars -> Python numbers, recursively."""
    if isinstance(value, Mapping):
        return {str(k): to_jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_jsonable(v) for v in value]
    if isinstance(value, os.PathLike):
        return str(value)
    if isinstance(value, (np.generic, torch.Tensor)) and np.ndim(value) == 0:
        return value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    return str(value)


def write_json(path: str | os.PathLike, data: Any) -> Path:
    return atomic_write_text(path, json.dumps(to_jsonable(data), indent=2, sort_keys=True) + "\n")


# ============================================================================ run folders

def run_folder_name(args, timestamp: str | None = None) -> str:
    """Folder name that says the configuration, e.g. ``mode=sparse+photo.input=rgbd.layers=18.lr=1e-05.bs=8.<time>``.

    ``args`` needs train_mode, input, layers, lr, batch_size; optional ablation fields are added
    only when they differ from the defaults.
    """
    parts = [f"mode={args.train_mode}", f"input={args.input}", f"layers={args.layers}",
             f"lr={args.lr:g}", f"bs={args.batch_size}"]
    extras = {"width": getattr(args, "width", None), "pairs": getattr(args, "pairs", 5),
              "skip": not getattr(args, "no_skip", False), "maxpool": getattr(args, "maxpool", False),
              "dropout": getattr(args, "dropout", 0.0)}
    defaults = {"width": None, "pairs": 5, "skip": True, "maxpool": False, "dropout": 0.0}
    parts += [f"{key}={value}" for key, value in extras.items() if value != defaults[key]]
    parts.append(timestamp or time.strftime("%Y%m%d-%H%M%S"))
    return ".".join(parts)


def create_run_dir(result_dir: str | os.PathLike, name: str) -> Path:
    """Create ``result_dir/name`` (``name-2``, ``name-3``, ... if it exists). Returns the folder."""
    result_dir = Path(result_dir)
    try:
        result_dir.mkdir(parents=True, exist_ok=True)
        for index in range(1, 1000):
            candidate = result_dir / (name if index == 1 else f"{name}-{index}")
            try:
                candidate.mkdir()
                return candidate
            except FileExistsError:
                continue
    except OSError as exc:  # read-only, full, or a file in the way
        raise write_failure(result_dir / name, exc, "create the run folder") from None
    raise FileExistsError(f"cannot create a new run folder for {name} under {result_dir}")


# ============================================================================ CSV logs

class CsvLog:
    """Per-epoch CSV log (one row per epoch, column ``epoch``); the header grows when new keys appear."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)

    def read(self) -> list[dict[str, str]]:
        """Rows as dicts of strings ([] when the file does not exist)."""
        if not self.path.is_file():
            return []
        with open(self.path, newline="") as handle:
            return [dict(row) for row in csv.DictReader(handle)]

    def header(self) -> list[str]:
        if not self.path.is_file():
            return []
        with open(self.path, newline="") as handle:
            return next(csv.reader(handle), [])

    def append(self, row: Mapping[str, Any]) -> None:
        """Append one row (values formatted with ``_csv_value``)."""
        row = {key: _csv_value(value) for key, value in row.items()}
        header = self.header()
        if not header:
            self._rewrite(list(row), [row])
        elif set(row) - set(header):
            self._rewrite(header + [key for key in row if key not in header], self.read() + [row])
        else:
            try:
                with open(self.path, "a", newline="") as handle:
                    csv.DictWriter(handle, fieldnames=header, restval="").writerow(row)
                    handle.flush()
            except OSError as exc:  # a row cut short is dropped on resume (drop_epochs_from)
                raise write_failure(self.path, exc) from None

    def drop_epochs_from(self, epoch: int) -> int:
        """Remove rows with epoch >= ``epoch`` (and unreadable ones); returns how many were removed."""
        rows = self.read()
        if not rows:
            return 0
        keep = [row for row in rows if _row_epoch(row) is not None and _row_epoch(row) < epoch]
        if len(keep) != len(rows):
            self._rewrite(self.header(), keep)
        return len(rows) - len(keep)

    def _rewrite(self, header: list[str], rows: list[Mapping[str, Any]]) -> None:
        buffer = io.StringIO()
        writer = csv.DictWriter(buffer, fieldnames=header, restval="", extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)
        atomic_write_text(self.path, buffer.getvalue())


def _row_epoch(row: Mapping[str, str]) -> int | None:
    try:
        return int(row.get("epoch") or "")
    except ValueError:
        return None


def _csv_value(value: Any) -> Any:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.9g}"
    return value


def write_best_txt(path: str | os.PathLike, rank_metric: str, row: Mapping[str, Any]) -> None:
    """``best.txt``: ``key=value`` lines: rank_metric, then the validation row (epoch, step, metrics)."""
    lines = [f"rank_metric={rank_metric}"] + [f"{key}={_csv_value(value)}" for key, value in row.items()]
    atomic_write_text(path, "\n".join(lines) + "\n")


# ============================================================================ RNG and checkpoints

def get_rng_state() -> dict[str, Any]:
    """States of torch (CPU, and CUDA when initialised), numpy and Python ``random`` as tensors/lists."""
    np_name, np_keys, np_pos, np_has_gauss, np_gauss = np.random.get_state()
    py_version, py_state, py_gauss = random.getstate()
    state = {
        "torch": torch.get_rng_state(),
        "numpy": {"name": np_name, "keys": torch.from_numpy(np_keys.astype(np.int64)), "pos": int(np_pos),
                  "has_gauss": int(np_has_gauss), "cached_gaussian": float(np_gauss)},
        "python": {"version": int(py_version), "state": torch.tensor(py_state, dtype=torch.int64),
                   "gauss_next": py_gauss},
    }
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: Mapping[str, Any]) -> None:
    """Restore what ``get_rng_state`` returned (CUDA states only where CUDA is in use)."""
    torch.set_rng_state(state["torch"].cpu())
    npst = state["numpy"]
    np.random.set_state((npst["name"], npst["keys"].numpy().astype(np.uint32), npst["pos"],
                         npst["has_gauss"], npst["cached_gaussian"]))
    pyst = state["python"]
    random.setstate((pyst["version"], tuple(int(v) for v in pyst["state"].tolist()), pyst["gauss_next"]))
    if "cuda" in state and torch.cuda.is_available() and len(state["cuda"]) == torch.cuda.device_count():
        torch.cuda.set_rng_state_all([s.cpu() for s in state["cuda"]])


def save_checkpoint(path: str | os.PathLike, state: Mapping[str, Any]) -> Path:
    """Write ``state`` (tensors and plain data only) atomically with torch.save."""
    payload = _on_cpu(dict(state))
    payload["format"] = CHECKPOINT_FORMAT
    return atomic_write(path, lambda handle: torch.save(payload, handle))


def _on_cpu(value: Any) -> Any:
    """``value`` with every tensor moved to the CPU (a checkpoint of a CUDA run loads anywhere with a plain
    ``torch.load(path, weights_only=True)``)."""
    if isinstance(value, torch.Tensor):
        return value.detach().cpu()
    if isinstance(value, Mapping):
        return {key: _on_cpu(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_on_cpu(item) for item in value)
    return value


def checkpoint_file_problem(path: str | os.PathLike) -> str | None:
    """Why ``path`` is not an intact checkpoint file, or None: empty, not a zip archive, or a member whose
    bytes no longer match the CRC-32 stored when it was written (``torch.load`` does not check it)."""
    size = Path(path).stat().st_size
    if size == 0:
        return "the file is empty (0 bytes: its write was cut short, or it was never a checkpoint)"
    try:
        with zipfile.ZipFile(path) as archive:
            damaged = archive.testzip()
    except zipfile.BadZipFile:
        return f"not a PyTorch checkpoint archive ({size} bytes; truncated, overwritten or another kind of file)"
    except Exception as exc:  # noqa: BLE001 (damaged headers surface as struct, zlib, EOF, ... errors)
        return f"the archive is damaged ({type(exc).__name__}: {exc})"
    if damaged is not None:
        return (f"the file is damaged: the bytes of {damaged} no longer match the checksum stored when it "
                "was written (disk or copy error)")
    return None


def _unpickling_problem(exc: BaseException) -> str:
    """One line on why ``torch.load(weights_only=True)`` refused a file (never torch's advice to retry
    with ``weights_only=False``, which would run arbitrary code)."""
    text = str(exc)
    found = re.search(r"Unsupported global: GLOBAL ([\w.]+)", text)
    if found:
        return (f"it holds a Python object ({found.group(1)}) besides tensors and plain data; this toolkit "
                "reads only such weights-only checkpoints and never unpickles arbitrary objects")
    lines = [line.strip() for line in text.splitlines() if line.strip() and "weights_only" not in line.lower()]
    return lines[0] if lines else f"unreadable ({type(exc).__name__})"


def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    """Read a checkpoint with ``weights_only=True`` after checking the archive's CRCs; errors name the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    problem = checkpoint_file_problem(path)
    if problem is not None:
        raise ValueError(f"cannot read checkpoint {path}: {problem}")
    try:
        state = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as exc:  # unpickling errors come in many types
        raise ValueError(f"cannot read checkpoint {path}: {_unpickling_problem(exc)}") from None
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(f"{path} is not a checkpoint of this toolkit (format {CHECKPOINT_FORMAT})")
    return state


# ============================================================================ distributed

@dataclass(frozen=True)
class DistContext:
    """Process placement: rank / world size from torchrun's environment, the device of this process."""
    rank: int
    world_size: int
    local_rank: int
    device: torch.device

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def cuda_wanted(device: str) -> bool:
    """Whether ``--device`` (auto / cpu / cuda) runs on CUDA here; ValueError for ``cuda`` without it."""
    if device == "cpu":
        return False
    available = torch.cuda.is_available()
    if device == "cuda" and not available:
        why = ("this torch is a CPU build (torch.version.cuda is None): install the CUDA build (README, "
               "Train on KITTI)") if torch.version.cuda is None else "no GPU is visible (CUDA_VISIBLE_DEVICES?)"
        raise ValueError(f"--device cuda: {why}")
    return available


def init_distributed(force_cpu: bool | str, timeout_min: float = 60.0) -> DistContext:
    """Read RANK / WORLD_SIZE / LOCAL_RANK (torchrun), pick the device (``force_cpu``: a bool, or --device's
    auto / cpu / cuda), start the process group
    (NCCL on CUDA, gloo on CPU) when there is more than one process; a collective that waits longer than
    ``timeout_min`` minutes for a process fails."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    device_choice = force_cpu if isinstance(force_cpu, str) else ("cpu" if force_cpu else "auto")
    use_cuda = cuda_wanted(device_choice)
    if use_cuda:
        n_local, n_gpus = int(os.environ.get("LOCAL_WORLD_SIZE", "1")), torch.cuda.device_count()
        if n_local > n_gpus:  # two ranks on one GPU: NCCL refuses them at the first collective
            raise ValueError(f"torchrun started {n_local} processes on this machine but it has {n_gpus} GPU(s): "
                             f"use --nproc_per_node={n_gpus} (one process per GPU; -b is per process), or --cpu")
        device = torch.device("cuda", local_rank)
        torch.cuda.set_device(device)
    else:
        device = torch.device("cpu")
    if world_size > 1 and not dist.is_initialized():
        # torch.distributed.nn.functional binds ``group=group.WORLD`` as the default argument of ten
        # functions when it is first imported, and DistributedDataParallel imports it (through
        # torch._dynamo). Imported after the process group exists, those defaults hold the WORLD group
        # for good: destroy_process_group cannot free it, and its gloo threads (pt_gloo_runloop,
        # gloo_tcp_loop) live on into interpreter teardown, which then aborts now and then with
        # "terminate called without an active exception". Imported first, the defaults are None.
        import torch.distributed.nn.functional as _defaults_bound_first  # noqa: F401
        dist.init_process_group(backend="nccl" if use_cuda else "gloo", rank=rank, world_size=world_size,
                                timeout=datetime.timedelta(minutes=timeout_min))
    return DistContext(rank=rank, world_size=world_size, local_rank=local_rank, device=device)


def shutdown_distributed() -> None:
    """Destroy the process group: its gloo threads end here, not at interpreter exit (when nothing else, e.g.
    a DDP wrapper, still holds the group). The group is freed under the GIL, so no tensor of a collective
    may have been dropped by its Python caller yet: a gloo worker would then need the GIL to free it, and
    the teardown deadlocks (``Trainer.comm_tensor`` keeps the trainer's own tensors alive)."""
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def barrier(ctx: DistContext) -> None:
    if ctx.distributed:
        dist.barrier()


class ResumableSampler(DistributedSampler):
    """DistributedSampler (shuffled by seed + epoch, sharded by rank) that can skip the first samples
    of an epoch, so that a run resumed mid-epoch sees exactly the samples it had not seen yet.

    Yields ``(epoch, index)`` pairs for ``EpochDataset``, which passes the epoch on to the dataset
    inside the worker processes (so that per-epoch augmentation also works with persistent workers).
    ``set_epoch`` clears the skip; call ``skip_first`` after it.
    """

    def __init__(self, dataset, num_replicas: int, rank: int, shuffle: bool = True, seed: int = 0):
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=shuffle, seed=seed,
                         drop_last=False)
        self.n_skip = 0

    def set_epoch(self, epoch: int) -> None:
        super().set_epoch(epoch)
        self.n_skip = 0

    def skip_first(self, n_samples: int) -> None:
        """Skip this process's first ``n_samples`` indices of the current epoch."""
        self.n_skip = max(int(n_samples), 0)

    def __iter__(self):
        return iter([(self.epoch, index) for index in list(super().__iter__())[self.n_skip:]])

    def __len__(self) -> int:
        return max(super().__len__() - self.n_skip, 0)


class EpochDataset(Dataset):
    """Wraps a dataset with ``set_epoch``; items are addressed by ``(epoch, index)`` (ResumableSampler)."""

    def __init__(self, dataset):
        self.dataset = dataset

    def __len__(self) -> int:
        return len(self.dataset)

    def __getitem__(self, key):
        epoch, index = key
        if hasattr(self.dataset, "set_epoch") and getattr(self.dataset, "epoch", None) != epoch:
            self.dataset.set_epoch(epoch)
        return self.dataset[index]


def worker_init(worker_id: int) -> None:
    """DataLoader workers ignore Ctrl-C (the main process handles it and saves a checkpoint) and
    seed numpy from their torch seed. (OpenCV's thread count is not touched here: changing it in a forked
    worker whose parent's OpenCV pool is running deadlocks the worker.)"""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    np.random.seed(torch.initial_seed() % 2 ** 32)


class GracefulInterrupt:
    """Context manager: the first SIGINT/SIGTERM sets ``requested`` (the loop stops at a safe point
    and saves a checkpoint), a second SIGINT raises KeyboardInterrupt at once."""

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, message: str = "interrupt: stopping after this step (Ctrl-C again to abort at once)"):
        self.message = message
        self.requested = False
        self._previous: dict[int, Any] = {}

    def _handle(self, signum, frame) -> None:
        if self.requested and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.requested = True
        print(f"\n{self.message}", flush=True)

    def __enter__(self) -> "GracefulInterrupt":
        if threading.current_thread() is threading.main_thread():
            for signum in self.SIGNALS:
                self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous.clear()


# ============================================================================ TensorBoard

class LazySummaryWriter:
    """SummaryWriter created on first use (and never when disabled, e.g. on ranks > 0).

    ``purge_step`` (resume) discards events at or after that step left by the interrupted run.
    """

    def __init__(self, log_dir: str | os.PathLike | None, enabled: bool, purge_step: int | None = None):
        self.log_dir = log_dir
        self.enabled = enabled and log_dir is not None
        self.purge_step = purge_step
        self._writer = None

    def _get(self):
        if self._writer is None:
            from torch.utils.tensorboard import SummaryWriter  # slow import: only when used
            self._writer = SummaryWriter(str(self.log_dir), purge_step=self.purge_step)
        return self._writer

    def scalars(self, prefix: str, values: Mapping[str, Any], step: int) -> None:
        """Log every finite number of ``values`` as ``prefix/key``."""
        if not self.enabled:
            return
        for key, value in values.items():
            if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
                self._get().add_scalar(f"{prefix}/{key}", value, step)

    def image(self, tag: str, image: np.ndarray, step: int) -> None:
        """image: H x W x 3 uint8 RGB."""
        if self.enabled:
            self._get().add_image(tag, image, step, dataformats="HWC")

    def flush(self) -> None:
        if self._writer is not None:
            self._writer.flush()

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None


# ============================================================================ numerics

def tensors_finite(tensors: Iterable[torch.Tensor]) -> bool:
    """Whether every element of ``tensors`` is finite (max and min propagate NaN; one sync in all)."""
    extremes = [e.float() for t in tensors if t.is_floating_point() and t.numel()
                for e in (t.detach().amax(), t.detach().amin())]
    return not extremes or bool(torch.isfinite(torch.stack(extremes)).all())
