"""The pre-training loop: OpenPCDet's per-iteration order, checkpoints every interval, resumable.

Every decision that changes what a rank does next is taken by all ranks together (`dist.flagged_ranks`): a
failed batch, a non-finite loss, too many bad scans, a stop signal (`preemption.Keeper`). One rank skipping a
step or stopping while the others enter the gradient all-reduce would pair the following collectives wrongly and
hang the job. Checkpoints inside an epoch and the resume from one: `midepoch.py`.
"""
import math
from contextlib import nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import tqdm

from ..backends.dist import barrier, flagged_ranks, gather_objects, sum_over_ranks, world_size
from ..checkpoints.files import checkpoint_state, prune_checkpoints, prune_mid_epoch, save_checkpoint
from ..checkpoints.weights import unwrap_model
from .midepoch import EpochProgress
from .optimization import current_lr, scheduler_for_epoch
from .preemption import Keeper, Preempted

MAX_NONFINITE_IN_A_ROW = 5
_HOST_KEYS = {"frame_id", "metadata", "bad_samples", "batch_size"}


class TrainingError(RuntimeError):
    pass


def load_data_to_device(batch_dict, device, float_dtype=torch.float32):
    """ndarrays → tensors on `device`; floats as `float_dtype`, integers and bools keep their type."""
    out = {}
    for key, val in batch_dict.items():
        if key in _HOST_KEYS or not isinstance(val, np.ndarray) or val.dtype == object:
            out[key] = val
            continue
        tensor = torch.from_numpy(val)
        if tensor.is_floating_point():
            tensor = tensor.to(float_dtype)
        out[key] = tensor.to(device, non_blocking=True)
    return out


class BadSampleMonitor:
    """Counts replaced scans and dropped non-finite points per epoch; stops the run past a fraction of bad scans
    (counted over all ranks, so every rank stops together)."""

    def __init__(self, max_fraction, logger, device="cpu"):
        self.max_fraction = max_fraction
        self.logger = logger
        self.device = device
        self.reset()

    def reset(self):
        self.seen, self.bad, self.nonfinite_points = 0, [], 0

    def update(self, batch):
        self.seen += batch["batch_size"]
        for message in batch.get("bad_samples", []):
            self.bad.append(message)
            self.logger.warning(f"bad sample replaced: {message}")
        nonfinite = int(np.sum(batch.get("num_nonfinite_points", 0)))
        if nonfinite:
            self.nonfinite_points += nonfinite
            self.logger.warning(f"dropped {nonfinite} NaN / inf points in frames {batch.get('frame_id')}")

    def check(self, epoch):
        seen, bad = sum_over_ranks([self.seen, len(self.bad)], self.device)
        if seen and bad > self.max_fraction * seen:
            examples = [m for messages in gather_objects(self.bad[:3]) for m in messages][:3]
            raise TrainingError(f"epoch {epoch}: {int(bad)} of {int(seen)} samples were bad (more than "
                                f"{self.max_fraction:.0%}), e.g. {examples}; fix or remove these files, or "
                                "raise DATA_CONFIG.MAX_BAD_SAMPLE_FRACTION")


def _next_batch(iterator):
    """(batch, None), (None, error message) when the loader raised, or (None, None) at the end. The end is the
    same on every rank (DistributedSampler gives each the same number of batches)."""
    try:
        return next(iterator), None
    except StopIteration:
        return None, None
    except Exception as err:  # e.g. too many bad scans in a row
        message = f"{type(err).__name__}: {err}"
        if "Original Traceback" in message:   # raised in a worker: its last line is the error itself
            message = [line for line in message.splitlines() if line.strip()][-1]
        return None, message


def _stop_on_data_error(error, device, epoch, it):
    failed = flagged_ranks(error is not None, device)
    if failed:
        messages = [m for m in gather_objects(error) if m]
        raise TrainingError(f"epoch {epoch} iteration {it}: the data loader failed on rank(s) {failed}: "
                            f"{messages[0]}")


def _skip_step(stats, logger, epoch, it, bad_ranks):
    stats["skipped"].append(it)
    logger.warning(f"epoch {epoch} iteration {it}: non-finite loss on rank(s) {bad_ranks}, step skipped on every rank")
    stats["in_a_row"] += 1
    if stats["in_a_row"] >= MAX_NONFINITE_IN_A_ROW:
        raise TrainingError(f"{MAX_NONFINITE_IN_A_ROW} non-finite losses in a row; lower OPTIMIZATION.LR or check "
                            "the data for broken scans")


def _optimizer_step(model, optimizer, loss, scaler, grad_clip):
    """Backward, clip, step (through the GradScaler when there is one); returns the gradient norm."""
    if scaler is not None:
        scaler.scale(loss).backward()
        scaler.unscale_(optimizer)
    else:
        loss.backward()
    grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), grad_clip)
    if scaler is not None:
        scaler.step(optimizer)    # skipped by the scaler when a gradient is inf / NaN: the same on every rank
        scaler.update()
    else:
        optimizer.step()
    unwrap_model(model).update_global_step()
    return grad_norm


def _log_step(bar, tb_log, picture, optimizer, loss_value, grad_norm, tb_dict, it):
    lr = current_lr(optimizer)
    bar.set_postfix(loss=f"{loss_value:.4f}", lr=f"{lr:.2e}")
    if tb_log is not None:
        tb_log.add_scalar("train/loss", loss_value, it)
        tb_log.add_scalar("meta_data/learning_rate", lr, it)
        tb_log.add_scalar("train/grad_norm", float(grad_norm), it)
        for key, val in tb_dict.items():
            tb_log.add_scalar("train/" + key, val, it)
    if picture is not None:
        picture.write(tb_log, it)


def _train_step(model, optimizer, batch, scheduler, optim_cfg, device, it, epoch, scaler, stats, logger, autocast,
                picture):
    """One iteration's step; (loss, gradient norm, tb_dict), or None when a non-finite loss on some rank skips it
    on every rank."""
    scheduler.step(it, epoch)
    batch = load_data_to_device(batch, device)
    optimizer.zero_grad(set_to_none=True)
    capture = picture.capture(model, it + 1) if picture is not None else nullcontext()
    with autocast, capture:
        ret_dict, tb_dict, _ = model(batch)
        loss = ret_dict["loss"].mean()
    bad_ranks = flagged_ranks(not bool(torch.isfinite(loss)), device)
    if bad_ranks:
        _skip_step(stats, logger, epoch, it, bad_ranks)
        return None
    grad_norm = _optimizer_step(model, optimizer, loss, scaler, optim_cfg.GRAD_NORM_CLIP)
    stats["steps"] += 1
    stats["in_a_row"] = 0
    return loss.item(), grad_norm, tb_dict


def train_one_epoch(model, optimizer, loader, scheduler, optim_cfg, device, accumulated_iter, epoch, rank,
                    tb_log, logger, scaler, bad_monitor, show_bar=True, amp_dtype=None, stats=None, picture=None,
                    progress=None):
    """One epoch; `accumulated_iter` counts loader iterations (skipped steps included), so the schedule and
    the resume point stay those of the epoch. `picture` (viz.training_picture.TrainingPicture) writes rank 0's
    BEV pictures. `progress` (midepoch.EpochProgress) holds a resumed epoch's start and its losses so far, and
    votes after each iteration (mid-epoch checkpoints, stop signals: it raises preemption.Preempted)."""
    model.train()
    device_type = torch.device(device).type
    autocast = torch.autocast(device_type, dtype=amp_dtype) if amp_dtype is not None else nullcontext()
    picture = picture if rank == 0 else None
    stats = stats if stats is not None else {"steps": 0, "skipped": [], "in_a_row": 0}
    losses = progress.losses if progress is not None else []
    bar = tqdm.tqdm(total=len(loader), desc=f"epoch {epoch}", leave=True, dynamic_ncols=True,
                    disable=(rank != 0 or not show_bar))
    iterator = iter(loader)
    if progress is not None:
        progress.started()
    while True:
        batch, error = _next_batch(iterator)
        _stop_on_data_error(error, device, epoch, accumulated_iter)
        if batch is None:
            break
        bad_monitor.update(batch)
        step = _train_step(model, optimizer, batch, scheduler, optim_cfg, device, accumulated_iter, epoch, scaler,
                           stats, logger, autocast, picture)
        accumulated_iter += 1
        if step is not None:
            losses.append(step[0])
            if rank == 0:
                _log_step(bar, tb_log, picture, optimizer, step[0], step[1], step[2], accumulated_iter)
        bar.update()
        if progress is not None:
            progress.after_iteration(accumulated_iter)
    bar.close()
    if rank == 0 and tb_log is not None:
        tb_log.add_scalar("train/bad_samples", len(bad_monitor.bad), accumulated_iter)
        tb_log.add_scalar("train/nonfinite_points", bad_monitor.nonfinite_points, accumulated_iter)
    return accumulated_iter, losses


@dataclass
class _Run:
    """What the checkpoints inside an epoch read (midepoch.EpochProgress)."""
    model: Any
    optimizer: Any
    scaler: Any
    cfg: Any
    loader: Any
    sampler: Any
    device: Any
    rank: int
    world_size: int
    logger: Any
    bad_monitor: Any
    stats: dict
    ckpt_dir: Path


def _end_of_epoch(run, epoch, total_epochs, losses, accumulated_iter, saves, max_ckpt_save_num):
    """The epoch's check, log line and checkpoint (rank 0 writes it); returns the epoch's mean loss."""
    run.bad_monitor.check(epoch)
    mean = float(np.mean(losses)) if losses else math.nan
    if run.rank != 0:
        return mean
    bad = run.bad_monitor
    run.logger.info(f"epoch {epoch + 1}/{total_epochs}: mean loss {mean:.4f} over {len(losses)} iterations, "
                    f"first {losses[0] if losses else math.nan:.4f}, last {losses[-1] if losses else math.nan:.4f}"
                    f", bad samples {len(bad.bad)}, NaN / inf points dropped {bad.nonfinite_points}")
    if saves:
        prune_checkpoints(run.ckpt_dir, max_ckpt_save_num)
        path = run.ckpt_dir / f"checkpoint_epoch_{epoch + 1}.pth"
        save_checkpoint(checkpoint_state(run.model, run.optimizer, epoch + 1, accumulated_iter, cfg=run.cfg,
                                         scaler=run.scaler), path)
        prune_mid_epoch(run.ckpt_dir, max_ckpt_save_num, up_to_it=accumulated_iter)
        run.logger.info(f"saved {path}")
    return mean


def train_model(model, optimizer, loader, sampler, scheduler, optim_cfg, device, start_epoch, total_epochs,
                start_iter, rank, tb_log, ckpt_dir, logger, ckpt_save_interval=1, max_ckpt_save_num=30,
                scaler=None, max_bad_fraction=0.1, show_bar=True, warmup=None, amp_dtype=None, picture=None, cfg=None,
                keeper=None, position=None):
    """Returns the mean loss of each epoch trained in this call, the loss of its first iteration, and
    {"steps": optimizer steps taken, "skipped": iterations skipped for a non-finite loss}.

    `warmup` (OpenPCDet's lr_warmup_scheduler) replaces `scheduler` while epoch < OPTIMIZATION.WARMUP_EPOCH;
    `cfg`, the resolved config, is stored in every checkpoint (with its feature list and the encoder class).
    `keeper` (preemption.Keeper): checkpoints inside an epoch and stop signals, which raise preemption.Preempted
    once the checkpoint is written; `position` (midepoch.Position): a mid-epoch checkpoint's place, resumed."""
    keeper = keeper if keeper is not None else Keeper(max_keep=max_ckpt_save_num)
    run = _Run(model, optimizer, scaler, cfg, loader, sampler, device, rank, world_size(), logger,
               BadSampleMonitor(max_bad_fraction, logger, device), {"steps": 0, "skipped": [], "in_a_row": 0},
               Path(ckpt_dir))
    accumulated_iter, epoch_means, first_loss = start_iter, [], math.nan
    for epoch in range(start_epoch, total_epochs):
        sampler.set_epoch(epoch)
        run.bad_monitor.reset()
        saves = (epoch + 1) % ckpt_save_interval == 0 or epoch + 1 == total_epochs
        resumed = position if position is not None and position.epoch == epoch else None
        progress = EpochProgress(run, keeper, epoch, saves, resumed=resumed)
        accumulated_iter, losses = train_one_epoch(
            model, optimizer, loader, scheduler_for_epoch(scheduler, warmup, epoch, optim_cfg), optim_cfg, device,
            accumulated_iter, epoch, rank, tb_log, logger, scaler, run.bad_monitor, show_bar=show_bar,
            amp_dtype=amp_dtype, stats=run.stats, picture=picture, progress=progress)
        if losses and math.isnan(first_loss):
            first_loss = losses[0]
        epoch_means.append(_end_of_epoch(run, epoch, total_epochs, losses, accumulated_iter, saves,
                                         max_ckpt_save_num))
        if saves:
            keeper.saved()       # --ckpt_save_minutes counts from the newest checkpoint, an epoch's too
        if progress.stop_ranks and epoch + 1 < total_epochs:   # stopped at the end of an epoch: its checkpoint
            barrier()
            raise Preempted(run.ckpt_dir / f"checkpoint_epoch_{epoch + 1}.pth", progress.stop_ranks, epoch,
                            accumulated_iter)
    return epoch_means, first_loss, run.stats
