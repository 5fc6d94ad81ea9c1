"""The pre-training loop: OpenPCDet's per-iteration order, checkpoints every interval, resumable."""
import math
from contextlib import nullcontext
from pathlib import Path

import numpy as np
import torch
import tqdm

from .checkpoint import checkpoint_state, prune_checkpoints, save_checkpoint
from .optimization import current_lr

MAX_NONFINITE_IN_A_ROW = 5
_HOST_KEYS = {"frame_id", "metadata", "bad_samples", "batch_size"}


class TrainingError(RuntimeError):
    pass


def load_data_to_device(batch_dict, device):
    """ndarrays → tensors on `device`; floats as float32, integers and bools keep their type."""
    out = {}
    for key, val in batch_dict.items():
        if key in _HOST_KEYS or not isinstance(val, np.ndarray) or val.dtype == object:
            out[key] = val
            continue
        tensor = torch.from_numpy(val)
        if tensor.is_floating_point():
            tensor = tensor.float()
        out[key] = tensor.to(device, non_blocking=True)
    return out


class BadSampleMonitor:
    """Counts replaced scans and dropped non-finite points per epoch; stops the run past a fraction of bad scans."""

    def __init__(self, max_fraction, logger):
        self.max_fraction = max_fraction
        self.logger = logger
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
        if self.seen and len(self.bad) > self.max_fraction * self.seen:
            raise TrainingError(f"epoch {epoch}: {len(self.bad)} of {self.seen} samples were bad (more than "
                                f"{self.max_fraction:.0%}), e.g. {self.bad[:3]}; fix or remove these files, or "
                                "raise DATA_CONFIG.MAX_BAD_SAMPLE_FRACTION")


def train_one_epoch(model, optimizer, loader, scheduler, optim_cfg, device, accumulated_iter, epoch, rank,
                    tb_log, logger, scaler, bad_monitor, show_bar=True):
    model.train()
    use_amp = scaler is not None
    autocast = torch.autocast("cuda", dtype=torch.float16) if use_amp else nullcontext()
    losses, nonfinite_in_a_row = [], 0
    bar = tqdm.tqdm(total=len(loader), desc=f"epoch {epoch}", leave=True, dynamic_ncols=True,
                    disable=(rank != 0 or not show_bar))
    for batch in loader:
        bad_monitor.update(batch)
        scheduler.step(accumulated_iter, epoch)
        batch = load_data_to_device(batch, device)
        optimizer.zero_grad(set_to_none=True)
        with autocast:
            ret_dict, tb_dict, _ = model(batch)
            loss = ret_dict["loss"].mean()
        if not torch.isfinite(loss):
            nonfinite_in_a_row += 1
            logger.warning(f"epoch {epoch} iter {accumulated_iter}: non-finite loss {loss.item()}, step skipped")
            if nonfinite_in_a_row >= MAX_NONFINITE_IN_A_ROW:
                raise TrainingError(f"{nonfinite_in_a_row} non-finite losses in a row; lower OPTIMIZATION.LR or "
                                    "check the data for broken scans")
            bar.update()
            continue
        nonfinite_in_a_row = 0
        if use_amp:
            scaler.scale(loss).backward()
            scaler.unscale_(optimizer)
        else:
            loss.backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(model.parameters(), optim_cfg.GRAD_NORM_CLIP)
        if use_amp:
            scaler.step(optimizer)
            scaler.update()
        else:
            optimizer.step()
        getattr(model, "module", model).update_global_step()
        accumulated_iter += 1

        loss_value = loss.item()
        losses.append(loss_value)
        lr = current_lr(optimizer)
        if rank == 0:
            bar.set_postfix(loss=f"{loss_value:.4f}", lr=f"{lr:.2e}")
            if tb_log is not None:
                tb_log.add_scalar("train/loss", loss_value, accumulated_iter)
                tb_log.add_scalar("meta_data/learning_rate", lr, accumulated_iter)
                tb_log.add_scalar("train/grad_norm", float(grad_norm), accumulated_iter)
                for key, val in tb_dict.items():
                    tb_log.add_scalar("train/" + key, val, accumulated_iter)
        bar.update()
    bar.close()
    if rank == 0 and tb_log is not None:
        tb_log.add_scalar("train/bad_samples", len(bad_monitor.bad), accumulated_iter)
        tb_log.add_scalar("train/nonfinite_points", bad_monitor.nonfinite_points, accumulated_iter)
    return accumulated_iter, losses


def train_model(model, optimizer, loader, sampler, scheduler, optim_cfg, device, start_epoch, total_epochs,
                start_iter, rank, tb_log, ckpt_dir, logger, ckpt_save_interval=1, max_ckpt_save_num=30,
                scaler=None, max_bad_fraction=0.1, show_bar=True):
    """Returns the mean loss of each epoch trained in this call, and the loss of its first iteration."""
    accumulated_iter = start_iter
    bad_monitor = BadSampleMonitor(max_bad_fraction, logger)
    epoch_means, first_loss = [], math.nan
    ckpt_dir = Path(ckpt_dir)
    for epoch in range(start_epoch, total_epochs):
        sampler.set_epoch(epoch)
        bad_monitor.reset()
        accumulated_iter, losses = train_one_epoch(
            model, optimizer, loader, scheduler, optim_cfg, device, accumulated_iter, epoch, rank, tb_log,
            logger, scaler, bad_monitor, show_bar=show_bar)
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
                save_checkpoint(checkpoint_state(model, optimizer, trained, accumulated_iter), path)
                logger.info(f"saved {path}")
    return epoch_means, first_loss
