"""The pre-training loop: OpenPCDet's per-iteration order, checkpoints every interval, resumable.

Every decision that changes what a rank does next is taken by all ranks together (`dist.flagged_ranks`): a
failed batch, a non-finite loss, too many bad scans. One rank skipping a step or stopping while the others
enter the gradient all-reduce would pair the following collectives wrongly and hang the job.
"""
import math
from contextlib import nullcontext
from pathlib import Path

import numpy as np
import torch
import tqdm

from .checkpoint import checkpoint_state, prune_checkpoints, save_checkpoint
from .dist import flagged_ranks, gather_objects, is_distributed, sum_over_ranks
from .optimization import current_lr, scheduler_for_epoch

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
    getattr(model, "module", model).update_global_step()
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


def train_one_epoch(model, optimizer, loader, scheduler, optim_cfg, device, accumulated_iter, epoch, rank,
                    tb_log, logger, scaler, bad_monitor, show_bar=True, amp_dtype=None, stats=None, picture=None):
    """One epoch; `accumulated_iter` counts loader iterations (skipped steps included), so the schedule and
    the resume point stay those of the epoch. `picture` (viz.training_picture.TrainingPicture) writes rank 0's
    BEV pictures."""
    model.train()
    device_type = torch.device(device).type
    autocast = torch.autocast(device_type, dtype=amp_dtype) if amp_dtype is not None else nullcontext()
    picture = picture if rank == 0 else None
    stats = stats if stats is not None else {"steps": 0, "skipped": [], "in_a_row": 0}
    losses = []
    bar = tqdm.tqdm(total=len(loader), desc=f"epoch {epoch}", leave=True, dynamic_ncols=True,
                    disable=(rank != 0 or not show_bar))
    iterator = iter(loader)
    while True:
        batch, error = _next_batch(iterator)
        _stop_on_data_error(error, device, epoch, accumulated_iter)
        if batch is None:
            break
        bad_monitor.update(batch)
        scheduler.step(accumulated_iter, epoch)
        batch = load_data_to_device(batch, device)
        optimizer.zero_grad(set_to_none=True)
        capture = picture.capture(model, accumulated_iter + 1) if picture is not None else nullcontext()
        with autocast, capture:
            ret_dict, tb_dict, _ = model(batch)
            loss = ret_dict["loss"].mean()
        bad_ranks = flagged_ranks(not bool(torch.isfinite(loss)), device)
        if bad_ranks:
            _skip_step(stats, logger, epoch, accumulated_iter, bad_ranks)
            accumulated_iter += 1
            bar.update()
            continue
        grad_norm = _optimizer_step(model, optimizer, loss, scaler, optim_cfg.GRAD_NORM_CLIP)
        stats["steps"] += 1
        stats["in_a_row"] = 0
        accumulated_iter += 1

        loss_value = loss.item()
        losses.append(loss_value)
        if rank == 0:
            _log_step(bar, tb_log, picture, optimizer, loss_value, grad_norm, tb_dict, accumulated_iter)
        bar.update()
    bar.close()
    if rank == 0 and tb_log is not None:
        tb_log.add_scalar("train/bad_samples", len(bad_monitor.bad), accumulated_iter)
        tb_log.add_scalar("train/nonfinite_points", bad_monitor.nonfinite_points, accumulated_iter)
    return accumulated_iter, losses


def train_model(model, optimizer, loader, sampler, scheduler, optim_cfg, device, start_epoch, total_epochs,
                start_iter, rank, tb_log, ckpt_dir, logger, ckpt_save_interval=1, max_ckpt_save_num=30,
                scaler=None, max_bad_fraction=0.1, show_bar=True, warmup=None, amp_dtype=None, picture=None, cfg=None):
    """Returns the mean loss of each epoch trained in this call, the loss of its first iteration, and
    {"steps": optimizer steps taken, "skipped": iterations skipped for a non-finite loss}.

    `warmup` (OpenPCDet's lr_warmup_scheduler) replaces `scheduler` while epoch < OPTIMIZATION.WARMUP_EPOCH;
    `cfg`, the resolved config, is stored in every checkpoint (with its feature list and the encoder class)."""
    accumulated_iter = start_iter
    bad_monitor = BadSampleMonitor(max_bad_fraction, logger, device)
    epoch_means, first_loss = [], math.nan
    stats = {"steps": 0, "skipped": [], "in_a_row": 0}
    ckpt_dir = Path(ckpt_dir)
    for epoch in range(start_epoch, total_epochs):
        sampler.set_epoch(epoch)
        bad_monitor.reset()
        accumulated_iter, losses = train_one_epoch(
            model, optimizer, loader, scheduler_for_epoch(scheduler, warmup, epoch, optim_cfg), optim_cfg, device,
            accumulated_iter, epoch, rank, tb_log, logger, scaler, bad_monitor, show_bar=show_bar,
            amp_dtype=amp_dtype, stats=stats, picture=picture)
        bad_monitor.check(epoch)
        if losses and math.isnan(first_loss):
            first_loss = losses[0]
        mean = float(np.mean(losses)) if losses else math.nan
        epoch_means.append(mean)
        if rank == 0:
            logger.info(f"epoch {epoch + 1}/{total_epochs}: mean loss {mean:.4f} over {len(losses)} iterations, "
                        f"first {losses[0] if losses else math.nan:.4f}, last {losses[-1] if losses else math.nan:.4f}"
                        f", bad samples {len(bad_monitor.bad)}, NaN / inf points dropped {bad_monitor.nonfinite_points}")
            trained = epoch + 1
            if trained % ckpt_save_interval == 0 or trained == total_epochs:
                prune_checkpoints(ckpt_dir, max_ckpt_save_num)
                path = ckpt_dir / f"checkpoint_epoch_{trained}.pth"
                save_checkpoint(checkpoint_state(model, optimizer, trained, accumulated_iter, cfg=cfg, scaler=scaler),
                                path)
                logger.info(f"saved {path}")
    return epoch_means, first_loss, stats
