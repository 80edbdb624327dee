"""Training: the ``Trainer`` (data, network, optimiser, run folder, logs, checkpoints) and the
training job (``--resume``, ``--final-eval``).

Call chain: ``Trainer.train -> run_epoch -> process_batch -> compute_losses -> log_step``, then
``end_epoch -> validate -> save_comparison`` and the checkpoints.

Resuming (``--resume RUN/last.pth``) continues in the checkpoint's run folder with the
checkpoint's options (options given on the command line override them). A run stopped by
Ctrl-C (or SIGTERM) mid-epoch saves ``last.pth`` at the next step boundary; resuming it continues
the *same* epoch with exactly the samples that epoch had not yet seen (the sampling order is a
function of --seed and the epoch). The epoch's running means travel in the checkpoint
(``EpochProgress``), so its train.csv row covers the whole epoch. A run killed outright (SIGKILL,
power loss) resumes from its last ``last.pth`` (written when an epoch's training ends, before its
validation, at each epoch end, and every --save-every-steps steps); rows logged after that
checkpoint are dropped from the CSV logs and rebuilt, so no epoch appears twice or blank.

Reliability (docs/training.md, "What survives what"): one process per run folder (``helper.RunLock``); a bad
data file or another error between steps saves a resumable ``last.pth`` first (never one with
non-finite weights); options given again on ``--resume`` (``--lr``, ``--weight-decay``,
``--lr-step``, ``--lr-gamma``) take effect; a mid-epoch resume refuses a changed training set.
"""
from __future__ import annotations

import math
import sys
import time
import warnings
from argparse import Namespace
from collections import defaultdict
from pathlib import Path
from typing import Any, Mapping

import torch
import torch.distributed as dist
from torch.utils.data import default_collate

import helper
import options
import visualize
from averaging import WeightAverage
from evaluate import evaluate_loader, flatten_results, gt_title, run_evaluate
from metrics import METRIC_KEYS, TrainingMetrics, is_better
from model import DepthCompletionNet, count_parameters
from wiring import (FREE_NETWORK_OPTIONS, NETWORK_OPTIONS, DataError, InputError, ReadErrors, amp_settings,
                    autocast, build_criterion, build_dataset, check_network_options, configure_backends,
                    drop_input_points, make_loader, model_inputs, model_kwargs, predict_batch, resolve_data_folder,
                    seed_everything, thin_beams, to_device)

# ============================================================================ training

def scale_max_depth(depth: torch.Tensor) -> float:
    """Top of a depth colour scale (metres): the data's maximum rounded up to 10 m (at least 10)."""
    return float(max(10.0, math.ceil(float(depth.max()) / 10.0) * 10.0))


def count_static_pairs(batch: Mapping[str, Any]) -> torch.Tensor:
    """(static pairs, nearby-frame pairs) of a batch as a float64 2-vector; zeros without nearby frames.

    ``pose_static`` / ``pose_static2``: N bool, True where the PnP translation was below
    --static-translation (the car stood still; that pair gets no photometric loss). Counted on the loader's
    CPU batch, without reading a value: no host synchronisation.
    """
    counts = torch.zeros(2, dtype=torch.float64)
    for key in ("pose_static", "pose_static2"):
        if key in batch:
            flags = torch.as_tensor(batch[key]).reshape(-1)
            counts += torch.stack([flags.sum().to(torch.float64), torch.tensor(flags.numel(), dtype=torch.float64)])
    return counts


class RunningMeans:
    """Means of named values over the steps of an epoch. A value may be a float or a 0-dim tensor: tensors
    are summed where they are (on the GPU: no host synchronisation per step) and read by ``means`` and
    ``state_dict``; non-finite values are left out either way."""

    def __init__(self):
        self.sums, self.counts = defaultdict(float), defaultdict(int)

    def update(self, values: Mapping[str, float | torch.Tensor]) -> None:
        for key, value in values.items():
            if value is None:
                continue
            if isinstance(value, torch.Tensor):
                finite = torch.isfinite(value)
                self.sums[key] = self.sums[key] + torch.where(finite, value.double(), 0.0)
                self.counts[key] = self.counts[key] + finite.to(torch.int64)
            elif math.isfinite(value):
                self.sums[key] += value
                self.counts[key] += 1

    def read(self) -> tuple[dict[str, float], dict[str, int]]:
        """(sums, counts) as Python numbers (one read of each device value)."""
        return ({key: float(value) for key, value in self.sums.items()},
                {key: int(value) for key, value in self.counts.items()})

    def means(self) -> dict[str, float]:
        sums, counts = self.read()
        return {key: sums[key] / counts[key] for key in sums if counts.get(key)}


# The running means of a training step: the criterion's parts and the step's timings (trainer.run_epoch).
MEAN_KEYS = ("depth", "photo", "smooth", "total", "time_data", "time_compute")


class EpochProgress:
    """What the train.csv row of the epoch under way is computed from: running means of the losses and
    timings, samples and (static) nearby-frame pairs seen, train RMSE / MAE and seconds of training.

    Saved in mid-epoch checkpoints (``state_dict``), so that a resumed epoch's row covers all of it.
    """

    def __init__(self):
        self.means, self.n_samples, self.seconds = RunningMeans(), 0, 0.0
        self.pair_counts = torch.zeros(2, dtype=torch.float64)  # static pairs, nearby-frame pairs
        self.metrics = TrainingMetrics()

    def state_dict(self) -> dict[str, Any]:
        sums, counts = self.means.read()
        return {"sums": sums, "counts": counts, "n_samples": self.n_samples,
                "seconds": self.seconds, "pair_counts": self.pair_counts.clone(),
                "metrics": self.metrics.state_dict()}

    def to_vector(self) -> list[float]:
        """The additive parts (loss / timing sums and counts, samples, pairs, train metric sums) as one vector,
        summed over the processes of torchrun by ``Trainer.combined_progress``."""
        metrics = self.metrics.state_dict()
        sums, counts = self.means.read()
        return ([sums.get(key, 0.0) for key in MEAN_KEYS] +
                [float(counts.get(key, 0)) for key in MEAN_KEYS] + [float(self.n_samples)] +
                self.pair_counts.tolist() + [metrics["sums"][key] for key in METRIC_KEYS] +
                [float(metrics["n_pixels"]), float(metrics["count"]), float(metrics["n_skipped"])])

    @classmethod
    def from_vector(cls, values: list[float], seconds: float) -> "EpochProgress":
        """The progress of a ``to_vector`` (e.g. summed over the processes); ``seconds`` of training."""
        n = len(MEAN_KEYS)
        progress = cls()
        for key, total, count in zip(MEAN_KEYS, values[:n], values[n:2 * n]):
            if count:
                progress.means.sums[key], progress.means.counts[key] = total, int(round(count))
        progress.n_samples, progress.seconds = int(round(values[2 * n])), seconds
        progress.pair_counts = torch.tensor(values[2 * n + 1:2 * n + 3], dtype=torch.float64)
        rest = values[2 * n + 3:]
        progress.metrics.load_state_dict({"sums": dict(zip(METRIC_KEYS, rest[:len(METRIC_KEYS)])),
                                          "n_pixels": int(round(rest[-3])), "count": int(round(rest[-2])),
                                          "n_skipped": int(round(rest[-1]))})
        return progress

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.means.sums.update({k: float(v) for k, v in state["sums"].items()})
        self.means.counts.update({k: int(v) for k, v in state["counts"].items()})
        self.n_samples, self.seconds = int(state["n_samples"]), float(state["seconds"])
        self.pair_counts = torch.as_tensor(state["pair_counts"], dtype=torch.float64).clone()
        self.metrics.load_state_dict(state["metrics"])


class NonFiniteLossError(RuntimeError):
    pass


class NonFiniteWeightsError(RuntimeError):
    """An optimiser step left non-finite weights (a corrupt optimiser state or a diverging run)."""


class Trainer:
    """Builds data, network, optimiser and run folder from the options and trains.

    Position in training: ``epoch`` (0-based, the epoch being / to be trained), ``batch_in_epoch``
    (training steps of that epoch already done) and ``global_step`` (all steps so far).
    """

    def __init__(self, args: Namespace, ctx: helper.DistContext, resume_state: Mapping[str, Any] | None = None,
                 init_state: Mapping[str, Any] | None = None):
        self.args, self.ctx, self.device = args, ctx, ctx.device
        self.init_state = init_state  # --init-from: the checkpoint whose network this run starts from
        seed_everything(args.seed + ctx.rank)
        self.data_folder = resolve_data_folder(args, ctx)
        self.train_set = build_dataset(args, "train", args.input, self.data_folder)
        self.val_set = (build_dataset(args, "select" if args.val == "select" else "val", args.input,
                                      self.data_folder) if ctx.is_main else None)
        self.net = self._build_network(resume_state)
        self.model = self._wrap_network(self.net)
        self.average = WeightAverage(self.net, args.ema_decay) if args.ema_decay else None  # --ema-decay
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=args.lr, weight_decay=args.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.StepLR(self.optimizer, step_size=args.lr_step, gamma=args.lr_gamma)
        self.criterion = build_criterion(args)
        self.amp_dtype, use_scaler = amp_settings(args.amp, self.device)
        self.scaler = torch.amp.GradScaler(self.device.type) if use_scaler else None
        self.epoch, self.batch_in_epoch, self.global_step = 0, 0, 0
        self.best: dict[str, Any] | None = None
        self.n_nonfinite = 0
        self.progress = EpochProgress()  # of the epoch under way
        self.progress_to_save: EpochProgress | None = None  # the progress of all processes, when combined
        self.run_lock: helper.RunLock | None = None  # a new run's folder (run_training locks a resumed one)
        self.stop: helper.GracefulInterrupt | None = None
        self.stop_now = False  # stop agreed by every process (set at step boundaries)
        self._comm: dict[str, torch.Tensor] = {}  # the tensors of this process's own collectives (comm_tensor)
        self.vis_max_depth = args.vis_max_depth
        if resume_state is not None:
            self._restore(resume_state)
        elif args.start_epoch:
            self._set_epoch_position(args.start_epoch)
        self.sampler = helper.ResumableSampler(self.train_set, ctx.world_size, ctx.rank, shuffle=True, seed=args.seed)
        self.train_loader = make_loader(helper.EpochDataset(self.train_set), args.batch_size, args, self.device,
                                        sampler=self.sampler)
        self.n_batches_per_epoch = math.ceil(self.sampler.num_samples / args.batch_size)
        self.val_loader = (make_loader(self.val_set, args.batch_size, args, self.device)
                           if self.val_set is not None else None)
        self.run_dir = self._prepare_run_dir(resume_state)
        self.writer = helper.LazySummaryWriter(
            self.run_dir / "tensorboard" if self.run_dir else None,
            enabled=ctx.is_main and not args.no_tensorboard,
            purge_step=self.global_step if resume_state is not None else None)
        self.train_log = helper.CsvLog(self.run_dir / "train.csv") if self.run_dir else None
        self.val_log = helper.CsvLog(self.run_dir / "val.csv") if self.run_dir else None
        if resume_state is not None and ctx.is_main:
            self.train_log.drop_epochs_from(self.epoch)
            self.val_log.drop_epochs_from(self.epoch)
        self._print_summary()

    # ------------------------------------------------------------------ construction
    def _build_network(self, resume_state: Mapping | None) -> torch.nn.Module:
        if resume_state is not None:
            net = DepthCompletionNet.from_config(resume_state["model_config"])
            if net.modality != self.args.input:
                raise InputError(f"--resume {self.args.resume}: the checkpoint's network takes input "
                                 f"{net.modality!r}, not --input {self.args.input}")
        elif self.init_state is not None:
            net = DepthCompletionNet.from_config(self.init_state["model_config"])  # with load_init_state's changes
            net.load_state_dict(self.init_state["model"])
        else:
            net = DepthCompletionNet(**model_kwargs(self.args, self.train_set))
        if self.args.sync_bn and self.ctx.distributed:
            if self.device.type != "cuda":
                raise InputError("--sync-bn needs CUDA (PyTorch's SyncBatchNorm is GPU-only); omit it on CPUs")
            net = torch.nn.SyncBatchNorm.convert_sync_batchnorm(net)
        net = net.to(self.device)
        if self.args.channels_last:
            net = net.to(memory_format=torch.channels_last)
        return net

    def _wrap_network(self, net: torch.nn.Module) -> torch.nn.Module:
        model = net
        if self.ctx.distributed:
            device_ids = [self.device.index] if self.device.type == "cuda" else None
            model = torch.nn.parallel.DistributedDataParallel(net, device_ids=device_ids)
        if self.args.compile:
            model = torch.compile(model)
        return model

    def _set_epoch_position(self, epoch: int, batch_in_epoch: int = 0) -> None:
        self.epoch, self.batch_in_epoch = epoch, batch_in_epoch
        scheduler = self.scheduler
        if epoch < scheduler.last_epoch:  # --start-epoch back on --resume: the schedule goes back too
            scheduler.last_epoch = epoch
            lrs = [base * scheduler.gamma ** (epoch // scheduler.step_size) for base in scheduler.base_lrs]
            for group, lr in zip(self.optimizer.param_groups, lrs):
                group["lr"] = lr
            scheduler._last_lr = lrs  # what get_last_lr() reports
        with warnings.catch_warnings():  # "scheduler.step() before optimizer.step()": intended here
            warnings.simplefilter("ignore")
            for _ in range(epoch - scheduler.last_epoch):
                scheduler.step()

    def _restore(self, state: Mapping[str, Any]) -> None:
        """Network, optimiser, scheduler, scaler, RNG and position from a checkpoint."""
        self.net.load_state_dict(state.get("train_model", state["model"]))  # "model" is the average with EMA
        if self.average is not None:
            if "train_model" in state:
                self.average.load(state["model"], state.get("ema"))
            else:  # the run trained without --ema-decay so far: the average starts at its weights
                self.average.load(self.net.state_dict(), None)
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        if self.scaler is not None and state.get("scaler"):
            self.scaler.load_state_dict(state["scaler"])
        self.global_step = int(state["step"])
        self.best = state.get("best")
        if self.best is not None and self.best.get("metric", self.args.rank_metric) != self.args.rank_metric:
            # another --rank-metric: its values are not comparable with the old best's, so the next
            # validation becomes best.pth (the old one is replaced then, not before)
            if self.ctx.is_main:
                print(f"--rank-metric {self.args.rank_metric} replaces {self.best['metric']}: the next validated "
                      "epoch becomes best.pth", flush=True)
            self.best = None
        self.vis_max_depth = self.vis_max_depth or state.get("vis_max_depth")
        if self.args.start_epoch is not None:
            self._set_epoch_position(self.args.start_epoch)
        else:
            self.epoch, self.batch_in_epoch = int(state["next_epoch"]), int(state["next_batch"])
        if self.batch_in_epoch and int(state.get("world_size", 1)) != self.ctx.world_size:
            warnings.warn("resuming mid-epoch with a different number of processes: restarting that epoch")
            self.batch_in_epoch = 0
        if self.ctx.world_size == 1:
            helper.set_rng_state(state["rng"])
        else:  # one saved state cannot serve every rank: derive fresh, distinct seeds
            seed_everything(self.args.seed + self.ctx.rank + 1000003 * self.global_step)
        if self.batch_in_epoch:
            self._check_resumed_epoch(state)
            if state.get("epoch_progress") and self.ctx.is_main:  # rank 0 logs the rows
                self.progress.load_state_dict(state["epoch_progress"])
        self._apply_optimiser_options()

    def _check_resumed_epoch(self, state: Mapping[str, Any]) -> None:
        """A mid-epoch resume skips the samples the epoch has seen: that needs the same training set and
        batch size (InputError otherwise, before any training)."""
        saved_n, saved_b = state.get("n_train_samples"), state.get("args", {}).get("batch_size")
        now_n, now_b = len(self.train_set), self.args.batch_size
        saved_seed = state.get("args", {}).get("seed")
        if saved_seed is not None and saved_seed != self.args.seed:  # the sample order follows the seed
            raise InputError(
                f"--resume {self.args.resume}: it stopped {self.batch_in_epoch} steps into epoch {self.epoch} with "
                f"--seed {saved_seed}, and the order of that epoch's samples follows the seed, so with --seed "
                f"{self.args.seed} the rest of it would skip the wrong samples: resume with --seed {saved_seed}, "
                f"or add --start-epoch {self.epoch} to train that epoch again from its start")
        if (saved_n is None or saved_n == now_n) and (saved_b is None or saved_b == now_b):
            return
        raise InputError(
            f"--resume {self.args.resume}: it stopped {self.batch_in_epoch} steps into epoch {self.epoch} with "
            f"{saved_n} training samples in batches of {saved_b}, but now there are {now_n} in batches of {now_b} "
            "(--max-train-samples, --batch-size or the training data changed), so the rest of that epoch would "
            f"skip the wrong samples: resume with the same settings, or add --start-epoch {self.epoch} to "
            "train that epoch again from its start")

    def _apply_optimiser_options(self) -> None:
        """Make the restored optimiser and scheduler follow --lr, --weight-decay, --lr-step and --lr-gamma
        (the checkpoint's values unless given again), so that what args.json records is what trains:
        lr = --lr x --lr-gamma ^ (epoch // --lr-step)."""
        a, scheduler, groups = self.args, self.scheduler, self.optimizer.param_groups
        wanted = (float(a.lr), float(a.weight_decay), int(a.lr_step), float(a.lr_gamma))
        restored = (float(scheduler.base_lrs[0]), float(groups[0]["weight_decay"]), int(scheduler.step_size),
                    float(scheduler.gamma))
        if wanted == restored:
            return
        scheduler.step_size, scheduler.gamma = a.lr_step, a.lr_gamma
        scheduler.base_lrs = [float(a.lr)] * len(groups)
        lr_now = float(a.lr) * float(a.lr_gamma) ** (scheduler.last_epoch // a.lr_step)
        for group in groups:
            group["initial_lr"], group["lr"], group["weight_decay"] = float(a.lr), lr_now, float(a.weight_decay)
        scheduler._last_lr = [lr_now] * len(groups)  # what get_last_lr() reports
        if self.ctx.is_main:
            print(f"resume: the optimiser follows the options (--lr {a.lr:g} --weight-decay {a.weight_decay:g} "
                  f"--lr-step {a.lr_step} --lr-gamma {a.lr_gamma:g}; the checkpoint had --lr {restored[0]:g} "
                  f"--weight-decay {restored[1]:g} --lr-step {restored[2]} --lr-gamma {restored[3]:g}): "
                  f"lr {lr_now:g} at epoch {self.epoch}", flush=True)

    def _prepare_run_dir(self, resume_state: Mapping | None) -> Path | None:
        """The run folder (rank 0 only): the checkpoint's when resuming, else a new one with args.json."""
        if not self.ctx.is_main:
            return None
        if resume_state is not None:
            run_dir = Path(self.args.resume).resolve().parent
            helper.remove_stale_temp_files(run_dir)
        else:
            name = self.args.run_name or helper.run_folder_name(self.args)
            run_dir = helper.create_run_dir(self.args.result_dir, name)
            self.run_lock = lock_run_folder(run_dir)
        helper.write_json(run_dir / "args.json", vars(self.args))
        helper.write_json(run_dir / "config.json", {
            "model": self.net_config(), "n_parameters": count_parameters(self.net),
            "train_loader": self.train_set.config.to_dict(), "val_loader": self.val_set.config.to_dict(),
            "data_folder": str(self.data_folder), "world_size": self.ctx.world_size})
        return run_dir

    def net_config(self) -> dict[str, Any]:
        return self.net.to_config() if hasattr(self.net, "to_config") else {}

    def _print_summary(self) -> None:
        if not self.ctx.is_main:
            return
        a = self.args
        print(f"run folder: {self.run_dir}\n"
              f"data: {self.data_folder}, layout {a.data_layout} ({len(self.train_set)} train / "
              f"{len(self.val_set)} val samples; val scored on {self.val_gt_title()})\n"
              f"network: ResNet-{a.layers} {self.net.modality}, {count_parameters(self.net) / 1e6:.2f} M parameters; "
              f"{self.start_description()}; "
              f"device {self.device}, {self.ctx.world_size} process(es), batch {a.batch_size} per process\n"
              f"training: mode {a.train_mode}, epochs {self.epoch}..{a.epochs - 1}, lr {a.lr:g}", flush=True)

    def start_description(self) -> str:
        """What the network starts from, for the summary line."""
        config = self.net.to_config()
        scaffold = config.get("scaffold", "none")
        if self.init_state is not None:
            start = f"weights of {self.args.init_from}"
        elif scaffold != "none":
            start = "untrained = the fill"
        else:
            return f"initial output {config['init_depth']:.2f} m"
        head = "" if config.get("scaffold_head", "residual") == "residual" else f", {config['scaffold_head']} head"
        head += "" if config.get("head_residual", True) else " without residual"
        return f"scaffold {scaffold}{head} ({start})"

    # ------------------------------------------------------------------ loop
    def train(self) -> int:
        """Train to --epochs. Returns the exit code (0, or 130 when interrupted)."""
        if self.epoch >= self.args.epochs and self.ctx.is_main:
            print(f"nothing to do: already trained {self.epoch} of --epochs {self.args.epochs}")
        with helper.GracefulInterrupt() as stop:
            self.stop = stop
            while self.epoch < self.args.epochs:
                train_row = self._run_epoch_or_save()
                if self.stop_now and self.batch_in_epoch < self.n_batches_per_epoch:
                    self.save_last()
                    return self._report_interrupt()
                self.end_epoch(train_row)
                if self.sync_stop():
                    return self._report_interrupt()
        self.writer.close()
        return 0

    def _run_epoch_or_save(self) -> dict[str, Any]:
        """``run_epoch``; on an error between steps (a bad sample, a crash) first save the position reached
        in last.pth, unless the weights or optimiser state are non-finite or the disk refuses writes."""
        try:
            return self.run_epoch()
        except Exception as exc:
            saved = None
            if not isinstance(exc, (helper.WriteError, NonFiniteLossError, NonFiniteWeightsError)):
                saved = self.save_emergency()
            where = (f"stopped at epoch {self.epoch}, {self.batch_in_epoch} steps into it; "
                     + (f"saved {saved}" if saved else "last.pth is as it was"))
            if isinstance(exc, DataError):
                resume = saved or (self.run_dir / "last.pth" if self.run_dir else "RUN/last.pth")
                raise DataError(f"{exc}; {where}: fix the file, then continue with --resume {resume} (or remove "
                                f"it and add --start-epoch {self.epoch})") from None
            if self.ctx.is_main and saved:
                print(f"training failed ({type(exc).__name__}); {where}", file=sys.stderr, flush=True)
            raise

    def save_emergency(self) -> Path | None:
        """last.pth at the current step boundary (rank 0), if every weight and optimiser state is finite.
        Returns its path, or None when nothing was saved."""
        if not self.ctx.is_main or self.run_dir is None:
            return None
        tensors = list(self.net.parameters()) + [value for state in self.optimizer.state.values()
                                                 for value in state.values() if torch.is_tensor(value)]
        if not helper.tensors_finite(tensors):
            return None
        try:
            self.save_last()
        except helper.WriteError:
            return None
        return self.run_dir / "last.pth"

    def run_epoch(self) -> dict[str, Any]:
        """One pass over the training set from ``batch_in_epoch`` on. Returns its train.csv row."""
        from tqdm import tqdm
        self.model.train()
        self.sampler.set_epoch(self.epoch)
        self.sampler.skip_first(self.batch_in_epoch * self.args.batch_size)
        if self.batch_in_epoch == 0:
            self.progress = EpochProgress()
        self.progress_to_save = None
        progress = self.progress  # restored from the checkpoint when resuming mid-epoch
        t_start, seconds_before = time.perf_counter(), progress.seconds
        bar = tqdm(self.train_loader, desc=f"epoch {self.epoch}", dynamic_ncols=True,
                   disable=self.args.no_progress or not self.ctx.is_main)
        t_ready = time.perf_counter()
        for index, batch in enumerate(ReadErrors(bar, "training sample")):
            t_data = time.perf_counter() - t_ready
            pair_counts = count_static_pairs(batch)  # on the loader's CPU tensors
            batch = to_device(batch, self.device, self.args.channels_last, non_blocking=self.device.type == "cuda")
            pred, total, parts = self.process_batch(batch)
            stepped = self.optimise(total)
            t_compute = time.perf_counter() - t_ready - t_data
            self.batch_in_epoch += 1
            self.global_step += 1
            progress.n_samples += len(batch["name"])
            progress.pair_counts += pair_counts
            if stepped:
                progress.means.update({**parts, "time_data": t_data, "time_compute": t_compute})
                if "gt" in batch:
                    progress.metrics.add(pred.detach().float(), batch["gt"])
            progress.seconds = seconds_before + time.perf_counter() - t_start
            self.log_step(bar, batch, pred, parts, t_data, t_compute, first=index == 0,
                          pair_counts=progress.pair_counts)
            if self.args.save_every_steps and self.global_step % self.args.save_every_steps == 0:
                self.progress_to_save = self.combined_progress()  # every process: a collective
                self.save_last()
                self.progress_to_save = None
            if self.stop_now:
                break
            t_ready = time.perf_counter()
        bar.close()
        progress.seconds = seconds_before + time.perf_counter() - t_start
        # every process's steps (torchrun): the means, counts and train metrics summed over the processes;
        # also what a checkpoint of this position saves (a stopped run's, the one before validation)
        progress = self.progress_to_save = self.combined_progress()
        row = {"epoch": self.epoch, "step": self.global_step, "lr": self.optimizer.param_groups[0]["lr"],
               "n_steps": self.batch_in_epoch, **progress.means.means(),
               "samples_per_s": progress.n_samples / max(progress.seconds, 1e-9),
               "time_epoch": progress.seconds}
        if progress.metrics.count:
            row.update({key: value for key, value in progress.metrics.mean().items() if key in ("rmse", "mae")})
        if self.train_set.config.with_near:
            n_static, n_pairs = progress.pair_counts.tolist()
            row.update({"static_pairs": int(n_static), "n_pairs": int(n_pairs)})
        return row

    def combined_progress(self) -> EpochProgress:
        """The epoch's progress over all processes (a collective under torchrun: every process calls it);
        on rank 0 after a mid-epoch resume it includes the steps before the stop (the other ranks restart
        from zero, so the sum counts each step once)."""
        if not self.ctx.distributed:
            return self.progress
        vector = self.comm_tensor("progress", self.progress.to_vector(), torch.float64)
        dist.all_reduce(vector)
        return EpochProgress.from_vector(vector.cpu().tolist(), self.progress.seconds)

    def comm_tensor(self, name: str, values: list[float], dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """The tensor of one of the trainer's collectives, filled with ``values``: one per ``name`` for the
        trainer's lifetime, never a fresh temporary. A gloo worker thread drops its reference to a finished
        collective's tensors a moment after the caller has its result; were the caller's tensor already gone,
        that last drop would need the GIL, which deadlocks a process-group teardown run under the GIL
        (rare hangs at the end of torchrun runs) and aborts at interpreter exit."""
        tensor = self._comm.get(name)
        if tensor is None or tensor.numel() != len(values) or tensor.dtype != dtype:
            tensor = self._comm[name] = torch.zeros(len(values), dtype=dtype, device=self.device)
        tensor.copy_(torch.tensor(values, dtype=dtype))
        return tensor

    def release_process_group(self) -> None:
        """End the process group while the trainer (and its collectives' tensors) is alive: drop the DDP
        wrapper (its reducer holds the group), then destroy the group, whose gloo threads end here."""
        self.model = self.net
        helper.shutdown_distributed()

    def process_batch(self, batch: Mapping[str, Any]) -> tuple[torch.Tensor, torch.Tensor, dict[str, float]]:
        """Forward pass (autocast) and losses. Returns (pred N x 1 x H x W metres, total loss, parts)."""
        inputs = targets = batch
        if getattr(self.args, "thin_beams", None) and self.model.training:  # the dropped scan lines are the target
            inputs = thin_beams(batch, self.args.thin_beams, self.train_set.n_beams_total)
            targets = {**batch, "d_hidden": inputs["d_hidden"]}
        elif self.args.drop_input_points > 0 and self.model.training and "d" in batch:
            inputs = drop_input_points(batch, self.args.drop_input_points,
                                       getattr(self.args, "drop_input_sampling", "fixed"))
            if getattr(self.args, "drop_loss", "all") == "dropped":  # the depth loss scores the hidden points only
                targets = {**batch, "d_hidden": (inputs["d"] <= 0) & (batch["d"] > 0)}
        with autocast(self.device, self.amp_dtype):
            pred = self.model(model_inputs(inputs, self.net.modality))
        pred = pred.float()
        total, parts = self.compute_losses(pred, targets)
        return pred, total, parts

    def compute_losses(self, pred: torch.Tensor, batch: Mapping[str, Any]) -> tuple[torch.Tensor, dict[str, float]]:
        """Losses of the train mode in float32: (total scalar, {"depth", "photo", "smooth", "total"})."""
        return self.criterion(pred, batch)

    def optimise(self, total: torch.Tensor) -> bool:
        """Backward + Adam step; a non-finite loss (on any process) skips the step. Returns True if stepped."""
        stop = bool(self.stop is not None and self.stop.requested)
        if self.ctx.distributed:  # every process must skip together, and stop together: one read of both
            flags = self.comm_tensor("step_flags", [0.0, float(stop)])
            flags[0] = (~torch.isfinite(total.detach())).to(flags.dtype)
            dist.all_reduce(flags, op=dist.ReduceOp.MAX)
            nonfinite, stop_flag = flags.tolist()
            finite, stop = nonfinite == 0, stop_flag > 0
        else:
            finite = bool(torch.isfinite(total.detach()))  # the step's one read before the update
        self.stop_now = stop
        self.optimizer.zero_grad(set_to_none=True)
        if not finite:
            self.n_nonfinite += 1
            warnings.warn(f"non-finite loss at epoch {self.epoch} step {self.global_step}: step skipped "
                          f"({self.n_nonfinite} in a row)")
            if self.n_nonfinite >= self.args.max_nonfinite:
                raise NonFiniteLossError(f"{self.n_nonfinite} non-finite losses in a row: stopping "
                                         "(lower --lr, or try without --amp)")
            return False
        self.n_nonfinite = 0
        if self.scaler is not None:
            self.scaler.scale(total).backward()
            scale_before = self.scaler.get_scale()
            self.scaler.step(self.optimizer)
            self.scaler.update()
            if self.scaler.get_scale() < scale_before:  # inf / NaN gradients: the scaler skipped the step
                return False  # so no EMA update, and the epoch's means leave it out
        else:
            total.backward()
            self.optimizer.step()
        if not helper.tensors_finite(self.net.parameters()):
            raise NonFiniteWeightsError(
                f"the weights became non-finite in the step at epoch {self.epoch}, step {self.global_step} (a "
                "corrupt optimiser state or a diverging run): stopped without saving; last.pth is as it was")
        if self.average is not None:
            self.average.update(self.net)
        return True

    def log_step(self, bar, batch: Mapping[str, Any], pred: torch.Tensor, parts: Mapping[str, float],
                 t_data: float, t_compute: float, first: bool, pair_counts: torch.Tensor | None = None) -> None:
        """Progress bar and TensorBoard scalars every --print-freq steps; images at an epoch's first step.

        ``pair_counts``: (static pairs, nearby-frame pairs) of this process so far in the epoch.
        """
        if not self.ctx.is_main:
            return
        if self.global_step % self.args.print_freq == 0 or first:
            postfix = dict(loss=f"{parts['total']:.4g}", data=f"{t_data:.2f}s", compute=f"{t_compute:.2f}s")
            if pair_counts is not None and pair_counts[1] > 0:
                postfix["static"] = f"{int(pair_counts[0])}/{int(pair_counts[1])}"
            bar.set_postfix(**postfix)
            self.writer.scalars("train", {**parts, "lr": self.optimizer.param_groups[0]["lr"],
                                          "time_data": t_data, "time_compute": t_compute}, self.global_step)
        if first and self.writer.enabled:
            self.log_train_images(batch, pred)

    def log_train_images(self, batch: Mapping[str, Any], pred: torch.Tensor) -> None:
        """TensorBoard: input, prediction, GT and (photometric modes) warped nearby image + error."""
        max_depth = self.vis_max_depth or scale_max_depth(batch["gt"] if "gt" in batch else batch["d"])
        cmap, step = self.args.colormap, self.global_step
        self.writer.image("train/rgb", visualize.image_to_uint8(batch["rgb"][0]), step)
        self.writer.image("train/sparse", visualize.colorize_depth(
            visualize.dilate_sparse(visualize.depth_to_numpy(batch["d"][0])), max_depth, cmap), step)
        self.writer.image("train/pred", visualize.colorize_depth(visualize.depth_to_numpy(pred[0]), max_depth, cmap), step)
        if "gt" in batch:
            self.writer.image("train/gt", visualize.colorize_depth(visualize.depth_to_numpy(batch["gt"][0]), max_depth, cmap), step)
        if "rgb_near" in batch:
            from inverse_warp import inverse_warp
            with torch.no_grad():
                warped, valid = inverse_warp(batch["rgb_near"][:1].float(), pred[:1].detach().float(),
                                             batch["pose"][:1].float(), batch["K"][:1].float())
            error = ((warped - batch["rgb"][:1].float()).abs().mean(1) * valid[:, 0]).cpu().numpy()[0]
            self.writer.image("train/warped_near", visualize.image_to_uint8(warped[0] * valid[0]), step)
            self.writer.image("train/photometric_error", visualize.colorize_error(error), step)

    def end_epoch(self, train_row: dict[str, Any]) -> None:
        """Validate (rank 0), log, save last/best, advance the epoch and the learning rate."""
        val_row = None
        if self.ctx.is_main:
            self.train_log.append(train_row)
            self.writer.scalars("epoch_train", train_row, self.epoch)
            self.save_last()  # the trained epoch survives its validation (a kill, a bad file); resuming re-validates
            try:
                val_row = self.validate()
            except DataError as exc:
                raise DataError(f"{exc}; the training of epoch {self.epoch} is saved in {self.run_dir / 'last.pth'}: "
                                f"fix the file, then continue with --resume {self.run_dir / 'last.pth'}") from None
        with warnings.catch_warnings():  # a run resumed after the epoch's last step made no optimiser step here
            warnings.filterwarnings("ignore", message=r"Detected call of `lr_scheduler.step\(\)` before")
            self.scheduler.step()
        completed = self.epoch
        self.epoch, self.batch_in_epoch = self.epoch + 1, 0
        if self.ctx.is_main:
            self.val_log.append(val_row)
            value = val_row.get(self.args.rank_metric)
            improved = value is not None and is_better(self.args.rank_metric, value,
                                                       None if self.best is None else self.best["value"])
            if improved:
                self.best = {"epoch": completed, "metric": self.args.rank_metric,
                             "value": val_row[self.args.rank_metric]}
            state = self.checkpoint_state(metrics=val_row)
            if improved:  # best before last: a kill in between re-runs this epoch, rewriting both
                helper.save_checkpoint(self.run_dir / "best.pth", state)
                helper.write_best_txt(self.run_dir / "best.txt", self.args.rank_metric, val_row)
            helper.save_checkpoint(self.run_dir / "last.pth", state)
            static = (f"; static pairs {train_row['static_pairs']}/{train_row['n_pairs']}"
                      if "n_pairs" in train_row else "")
            print(f"epoch {completed}: val {self.args.rank_metric} = {value if value is None else f'{value:.4g}'}"
                  f" ({self.val_gt_title()}){' (best)' if improved else ''}; train loss "
                  f"{train_row.get('total', float('nan')):.4g}{static}", flush=True)
        helper.barrier(self.ctx)

    def validate(self) -> dict[str, Any]:
        """Metrics on the validation set (rank 0), the comparison image, TensorBoard. Returns the val.csv row."""
        t_start = time.perf_counter()
        self.net.eval()
        results = evaluate_loader(self.eval_net, ReadErrors(self.val_loader, "validation sample"), self.device,
                                  amp_dtype=self.amp_dtype, channels_last=self.args.channels_last,
                                  progress=not self.args.no_progress)
        row = {"epoch": self.epoch, "step": self.global_step, "gt_kind": self.val_set.gt_kind,
               **flatten_results(results["model"]), "time_val": time.perf_counter() - t_start}
        self.writer.scalars("val", {k: v for k, v in row.items() if k not in ("epoch", "step")}, self.epoch)
        self.save_comparison()
        self.net.train()
        return row

    def val_gt_title(self) -> str:
        """What the validation "gt" region is, e.g. "semi-dense GT" or "held-out LiDAR (10 %)"."""
        return gt_title(self.val_set.gt_kind, getattr(self.val_set.config, "holdout_fraction", None))

    def save_comparison(self) -> None:
        """images/epoch_XXX.png: rgb | sparse | prediction | GT of fixed validation samples (net in eval mode)."""
        n_vis = min(self.args.vis_samples, len(self.val_set))
        if n_vis == 0:
            return
        batch = default_collate([self.val_set[i] for i in range(n_vis)])
        pred = predict_batch(self.eval_net, batch, self.device, self.amp_dtype, self.args.channels_last).cpu()
        gt = batch.get("gt_dense", batch.get("gt"))
        if self.vis_max_depth is None:  # fixed for the whole run, from the data
            self.vis_max_depth = scale_max_depth(gt if gt is not None else batch["d"])
        rows = [{"rgb": batch["rgb"][i], "d": batch["d"][i], "pred": pred[i],
                 "gt": None if gt is None else gt[i]} for i in range(n_vis)]
        gt_column = ("dense GT (synthetic)" if "gt_dense" in batch else
                     self.val_gt_title() + " (scored)" if gt is not None else "no GT")
        grid = visualize.comparison_grid(rows, self.vis_max_depth, self.args.colormap,
                                         titles=(*visualize.GRID_TITLES[:3], gt_column))
        visualize.save_image(self.run_dir / "images" / f"epoch_{self.epoch:03d}.png", grid)
        self.writer.image("val/comparison", grid, self.epoch)

    # ------------------------------------------------------------------ checkpoints
    @property
    def eval_net(self) -> torch.nn.Module:
        """The network that is validated and saved as "model": the weight average with --ema-decay."""
        return self.net if self.average is None else self.average.net

    def checkpoint_state(self, metrics: Mapping[str, Any] | None = None) -> dict[str, Any]:
        """Everything needed to resume at the current position; tensors and plain data only.
        With --ema-decay, "model" holds the averaged weights and "train_model" the trained ones."""
        averaged = {} if self.average is None else {"train_model": self.net.state_dict(),
                                                    "ema": self.average.state_dict()}
        return {
            "model": self.eval_net.state_dict(), **averaged, "optimizer": self.optimizer.state_dict(),
            "scheduler": self.scheduler.state_dict(),
            "scaler": self.scaler.state_dict() if self.scaler is not None else None,
            "next_epoch": self.epoch, "next_batch": self.batch_in_epoch, "step": self.global_step,
            "rng": helper.get_rng_state(), "model_config": helper.to_jsonable(self.net_config()),
            "args": helper.to_jsonable(vars(self.args)), "best": self.best,
            "metrics": helper.to_jsonable(dict(metrics or {})), "world_size": self.ctx.world_size,
            "vis_max_depth": self.vis_max_depth, "torch_version": str(torch.__version__),
            "gt_kind": self.val_set.gt_kind if self.val_set is not None else None,
            "epoch_progress": (self.progress_to_save or self.progress).state_dict() if self.batch_in_epoch else None,
            "n_train_samples": len(self.train_set),
        }

    def save_last(self) -> None:
        if self.ctx.is_main:
            helper.save_checkpoint(self.run_dir / "last.pth", self.checkpoint_state())

    def sync_stop(self) -> bool:
        """Whether any process was asked to stop (all processes agree)."""
        stop = bool(self.stop is not None and self.stop.requested)
        if self.ctx.distributed:
            flag = self.comm_tensor("stop", [float(stop)])
            dist.all_reduce(flag, op=dist.ReduceOp.MAX)
            stop = flag.item() > 0
        self.stop_now = stop
        return stop

    def _report_interrupt(self) -> int:
        """Tell how to continue; returns the exit code of an interrupted run (130, as for SIGINT)."""
        self.writer.close()
        if self.ctx.is_main:
            print(f"stopped at epoch {self.epoch}, {self.batch_in_epoch} steps into it; checkpoint "
                  f"{self.run_dir / 'last.pth'}; continue with\n"
                  f"  {helper.main_command('--resume', self.run_dir / 'last.pth')}", flush=True)
        return 130


def _record_network_options(args: Namespace, config: Mapping[str, Any]) -> None:
    """The options of ``args`` set to the network of ``config`` (so that args.json says what was trained)."""
    for option, key in {**NETWORK_OPTIONS, **FREE_NETWORK_OPTIONS, "pairs": "pairs", "maxpool": "maxpool",
                        "activation": "activation"}.items():
        setattr(args, option, not config[key] if option.startswith("no_") else config[key])
    args.no_skip = not config["skip"]


def check_resume_network(args: Namespace, explicit: set[str], state: Mapping[str, Any]) -> None:
    """--resume continues the checkpoint's network: an explicit network option that disagrees is an InputError."""
    config = DepthCompletionNet.from_config(state["model_config"]).to_config()
    check_network_options(args, explicit, config, "--resume", args.resume)


def load_init_state(args: Namespace, explicit: set[str]) -> dict[str, Any]:
    """--init-from: the checkpoint (network config + weights); the network options of ``args`` are set
    from it, and one given explicitly that disagrees is an InputError."""
    if args.resume:
        raise InputError("--init-from starts a new run from a checkpoint's weights; --resume continues a run: "
                         "give one of them")
    try:
        state = helper.load_checkpoint(args.init_from)
    except (FileNotFoundError, ValueError) as exc:
        raise InputError(f"--init-from: {exc}") from None
    if "model_config" not in state or "model" not in state:
        raise InputError(f"--init-from {args.init_from}: the checkpoint holds no network")
    config = DepthCompletionNet.from_config(state["model_config"]).to_config()
    changes = check_network_options(args, explicit, config, "--init-from", args.init_from,
                                    free=(*FREE_NETWORK_OPTIONS, "scaffold"))
    if not changes.get("head_residual", True) and config["scaffold_head"] == "residual":
        raise InputError(f"--no-head-residual drops the residual of the select or lines head; --init-from "
                         f"{args.init_from} has the residual head")
    state = {**state, "model_config": {**config, **changes}}
    _record_network_options(args, state["model_config"])
    if args.train_mode.endswith("photo") and "d" not in args.input:
        raise InputError(f"--train-mode {args.train_mode} needs sparse depth in the input, but the --init-from "
                         f"network takes {args.input!r}")
    return state


def run_training(args: Namespace, argv: list[str] | None) -> int:
    resume_state = init_state = None
    explicit = options.explicit_options(argv)
    if args.init_from:
        init_state = load_init_state(args, explicit)
    if args.resume:
        try:
            resume_state = helper.load_checkpoint(args.resume)
        except (FileNotFoundError, ValueError) as exc:
            raise InputError(f"--resume: {exc}") from None
        missing = [key for key in ("optimizer", "scheduler", "next_epoch", "step") if key not in resume_state]
        if missing:
            raise InputError(f"--resume {args.resume}: a weights-only checkpoint (exported or shipped; no "
                             f"{', '.join(missing)}) cannot be continued: start a new run from its weights with "
                             f"--init-from {args.resume}")
        args = options.merge_resumed_args(resume_state.get("args", {}), args, explicit)
        if "model_config" in resume_state:
            check_resume_network(args, explicit, resume_state)
    try:
        ctx = helper.init_distributed(args.device, args.dist_timeout)
    except ValueError as exc:  # --device cuda without CUDA, more local processes than GPUs
        raise InputError(str(exc)) from None
    configure_backends(ctx.device, args.deterministic)
    locks = []  # the run folder's lock, held until the job (and --final-eval) ends
    trainer = None
    try:
        try:
            check_sync_bn(args, ctx, explicit)
            if ctx.is_main:  # before any data work: a second --resume of the run, a read-only folder stop here
                if args.resume:
                    locks.append(lock_run_folder(Path(args.resume).resolve().parent))
                helper.check_writable(Path(args.resume).resolve().parent if args.resume else args.result_dir)
            trainer = Trainer(args, ctx, resume_state, init_state)
            locks.append(trainer.run_lock)
            code = trainer.train()
        except (NonFiniteLossError, NonFiniteWeightsError) as exc:
            print(f"main.py: error: {exc}", file=sys.stderr, flush=True)
            return 1
        finally:
            if trainer is not None:
                trainer.release_process_group()  # the group ends before the trainer's collective tensors
            else:
                helper.shutdown_distributed()
        if code == 0 and args.final_eval and ctx.is_main:
            chosen = "best" if args.final_eval is True else args.final_eval  # True: a run of an older version
            code = run_final_evaluation(trainer.run_dir / f"{chosen}.pth", args)
        return code
    finally:
        for lock in locks:
            if lock is not None:
                lock.release()


def lock_run_folder(run_dir: Path) -> helper.RunLock:
    """The run folder's lock; InputError naming the process that holds it."""
    try:
        return helper.RunLock(run_dir)
    except helper.RunFolderBusy as exc:
        raise InputError(str(exc)) from None


def check_sync_bn(args: Namespace, ctx: helper.DistContext, explicit: set[str]) -> None:
    """--sync-bn needs several processes (torchrun) on CUDA: refused otherwise when given on the command
    line; inherited from a resumed run's options, it is switched off with a warning (and so recorded)."""
    if not args.sync_bn:
        return
    if not ctx.distributed:
        problem = "synchronises BatchNorm across the processes of torchrun, and this is a single process"
    elif ctx.device.type != "cuda":
        problem = "needs CUDA (PyTorch's SyncBatchNorm is GPU-only)"
    else:
        return
    if "sync_bn" in explicit:
        raise InputError(f"--sync-bn {problem}: omit it")
    warnings.warn(f"--sync-bn of the resumed run {problem}: off for this run")
    args.sync_bn = False


def run_final_evaluation(checkpoint: Path, train_args: Namespace) -> int:
    """--final-eval: evaluate the run's last (or best) checkpoint beside the classical fills (--baselines)."""
    argv = ["--evaluate", str(checkpoint), "--baselines", "--no-progress", "--device", train_args.device]
    if train_args.max_val_samples:
        argv += ["--max-val-samples", str(train_args.max_val_samples)]
    if train_args.threads:
        argv += ["--threads", str(train_args.threads)]
    return run_evaluate(options.parse_args(argv), argv)


