"""Optimizers and learning-rate schedules configured by an OpenPCDet-style OPTIMIZATION block.

Every scheduler here is stateless: `step(it)` sets the learning rate for the absolute iteration `it`,
so resuming is just calling it with the resumed iteration.
"""
import math

import torch
from torch import nn

OPTIMIZERS = ("adam", "sgd", "adam_onecycle")


def _require(optim_cfg, *keys):
    values = []
    for key in keys:
        if optim_cfg.get(key) is None:
            raise ValueError(
                f"OPTIMIZATION.{key} is required for OPTIMIZATION.OPTIMIZER={optim_cfg.get('OPTIMIZER')!r}"
            )
        values.append(optim_cfg[key])
    return values


def _leaf_param_groups(model):
    """Trainable parameters of the leaf modules, split into (non-BatchNorm, BatchNorm) lists."""
    plain, bn, seen = [], [], set()
    for module in model.modules():
        if next(module.children(), None) is not None:
            continue
        target = bn if isinstance(module, nn.modules.batchnorm._BatchNorm) else plain
        for p in module.parameters(recurse=False):
            if p.requires_grad and id(p) not in seen:
                seen.add(id(p))
                target.append(p)
    for name, p in model.named_parameters():
        if p.requires_grad and id(p) not in seen:
            raise ValueError(
                f"parameter {name!r} belongs to a module that has child modules, so adam_onecycle "
                "(which gathers parameters from leaf modules only) would never train it; "
                "move it into a leaf module (a module without children)"
            )
    return plain, bn


def build_optimizer(model, optim_cfg):
    name = optim_cfg.get("OPTIMIZER")
    if name not in OPTIMIZERS:
        raise ValueError(f"unknown OPTIMIZATION.OPTIMIZER {name!r}; allowed: {', '.join(OPTIMIZERS)}")
    lr, wd = (float(v) for v in _require(optim_cfg, "LR", "WEIGHT_DECAY"))
    if name == "adam":
        return torch.optim.Adam(model.parameters(), lr=lr, weight_decay=wd)
    if name == "sgd":
        (momentum,) = _require(optim_cfg, "MOMENTUM")
        return torch.optim.SGD(model.parameters(), lr=lr, weight_decay=wd, momentum=float(momentum))

    (moms,) = _require(optim_cfg, "MOMS")
    betas = optim_cfg.get("BETAS")
    beta2 = float(betas[1]) if betas is not None else 0.99
    plain, bn = _leaf_param_groups(model)
    # AdamW decays every parameter (BatchNorm included) by lr * wd before the Adam step, which is
    # the "true weight decay, bn_wd=True" update of OpenPCDet's fastai wrapper.
    return torch.optim.AdamW(
        [{"params": plain}, {"params": bn}], lr=lr, betas=(float(moms[0]), beta2), weight_decay=wd
    )


def _cos_anneal(start, end, fraction):
    return end + (start - end) / 2.0 * (math.cos(math.pi * fraction) + 1.0)


class OneCycle:
    """fastai's one-cycle policy: cosine lr warm-up to `lr_max`, then cosine decay; beta1 mirrors it."""

    def __init__(self, optimizer, total_steps, lr_max, moms, div_factor, pct_start):
        self.optimizer = optimizer
        self.total_steps = int(total_steps)
        low = lr_max / div_factor
        split = int(pct_start * self.total_steps)
        # (first step, length, (lr from, lr to), (beta1 from, beta1 to))
        self.phases = (
            (0, split, (low, lr_max), (moms[0], moms[1])),
            (split, self.total_steps - split, (lr_max, low / 1e4), (moms[1], moms[0])),
        )

    def values(self, it):
        """(lr, beta1) at iteration `it`."""
        start, length, lrs, moms = self.phases[1]
        if it < self.phases[1][0]:
            start, length, lrs, moms = self.phases[0]
        fraction = min(max((it - start) / length, 0.0), 1.0) if length > 0 else 1.0
        return _cos_anneal(*lrs, fraction), _cos_anneal(*moms, fraction)

    def step(self, it, epoch=None):
        lr, beta1 = self.values(it)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
            group["betas"] = (beta1, group["betas"][1])


class StepDecay:
    """lr * LR_DECAY**(number of DECAY_STEP_LIST epochs reached), floored at LR_CLIP."""

    def __init__(self, optimizer, iters_per_epoch, lr, decay_epochs, decay, lr_clip):
        self.optimizer = optimizer
        self.iters_per_epoch = int(iters_per_epoch)
        self.lr, self.decay_epochs, self.decay, self.lr_clip = lr, list(decay_epochs), decay, lr_clip

    def values(self, it):
        epoch = it // self.iters_per_epoch
        factor = 1.0
        for decay_epoch in self.decay_epochs:
            if epoch >= decay_epoch:
                factor *= self.decay
        return max(self.lr * factor, self.lr_clip) if self.lr > 0 else 0.0

    def step(self, it, epoch=None):
        lr = self.values(it)
        for group in self.optimizer.param_groups:
            group["lr"] = lr


class CosineWarmup:
    """Cosine ramp of the lr from `start_lr` to `lr` over the first `warmup_iters` iterations."""

    def __init__(self, optimizer, warmup_iters, lr, start_lr):
        self.optimizer = optimizer
        self.warmup_iters = int(warmup_iters)
        self.lr, self.start_lr = lr, start_lr

    def values(self, it):
        fraction = min(it / self.warmup_iters, 1.0) if self.warmup_iters > 0 else 1.0
        return _cos_anneal(self.start_lr, self.lr, fraction)

    def step(self, it, epoch=None):
        lr = self.values(it)
        for group in self.optimizer.param_groups:
            group["lr"] = lr


def build_scheduler(optimizer, total_iters_each_epoch, total_epochs, last_epoch, optim_cfg):
    """Returns (lr_scheduler, lr_warmup_scheduler), the latter None unless LR_WARMUP is set.

    As in OpenPCDet, the warm-up scheduler replaces the main one while epoch < WARMUP_EPOCH, and
    adam_onecycle has no separate warm-up. The lr for the resume point, iteration
    (last_epoch + 1) * total_iters_each_epoch, is applied right away.
    """
    lr = float(_require(optim_cfg, "LR")[0])
    warmup = None
    if optim_cfg.get("OPTIMIZER") == "adam_onecycle":
        moms, div_factor, pct_start = _require(optim_cfg, "MOMS", "DIV_FACTOR", "PCT_START")
        scheduler = OneCycle(
            optimizer, total_iters_each_epoch * total_epochs, lr,
            (float(moms[0]), float(moms[1])), float(div_factor), float(pct_start),
        )
    else:
        decay_list, decay, clip = _require(optim_cfg, "DECAY_STEP_LIST", "LR_DECAY", "LR_CLIP")
        scheduler = StepDecay(optimizer, total_iters_each_epoch, lr, decay_list, float(decay), float(clip))
        if optim_cfg.get("LR_WARMUP"):
            warmup_epochs, div_factor = _require(optim_cfg, "WARMUP_EPOCH", "DIV_FACTOR")
            warmup = CosineWarmup(
                optimizer, warmup_epochs * total_iters_each_epoch, lr, lr / float(div_factor)
            )
    start_it = (last_epoch + 1) * total_iters_each_epoch
    in_warmup = warmup is not None and start_it < warmup.warmup_iters
    (warmup if in_warmup else scheduler).step(start_it)
    return scheduler, warmup


def scheduler_for_epoch(scheduler, warmup, epoch, optim_cfg):
    """OpenPCDet's rule: the warm-up scheduler (if any) replaces the main one while epoch < WARMUP_EPOCH, after a
    resume too (both are stateless, so the absolute iteration is all they need)."""
    if warmup is not None and epoch < optim_cfg.WARMUP_EPOCH:
        return warmup
    return scheduler


def current_lr(optimizer):
    return optimizer.param_groups[0]["lr"]
