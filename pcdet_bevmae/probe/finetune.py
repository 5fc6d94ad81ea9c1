"""The fine-tuning probe: the probe's head on the encoder's BEV map, with the encoder training too.

Per run (one init, one number of labelled frames, one seed s):

1. the encoder (VFE + backbone_3d + HeightCompression) is built at a random init drawn from s, then, for a
   checkpoint, its encoder weights are loaded (so a checkpoint's encoder is the same for every seed);
2. BatchNorm statistics are re-estimated on the labelled frames (cumulative average, no gradients), the same for
   both inits: a random init has none, a pre-trained one has those of masked inputs;
3. the head is drawn from s (identical for both inits) and standardizes with the per-channel statistics of the
   labelled frames' BEV maps of that pass (fixed buffers);
4. `steps` Adam steps, the same for every number of frames: batches of `batch_size` frames in an order drawn from
   s (a fresh permutation per pass, identical for both inits); head lr `lr`, encoder lr `encoder_lr`; both follow
   one cosine decay to 0; the first `warmup_steps` train the head alone (the encoder runs without gradients);
5. BatchNorm statistics are re-estimated on the labelled frames once more, the encoder goes to eval mode, and
   the held-out frames are scored as the frozen probe scores them (`probe_map`).

Nothing here reads a held-out frame before step 5.
"""
import contextlib
import copy
import math
import time

import numpy as np
import torch

from ..datasets.dataset import collate_batch
from ..engine.trainer import load_data_to_device
from ..processor.sample_rng import seed_global_rngs
from .augment import GridSymmetries
from .errors import ProbeError
from .features import FrameSet, build_probe_model, encoder_modules, encoder_output, load_probe_encoder
from .head import ProbeHead, batch_targets, probe_loss
from .metrics import THRESHOLDS, evaluate
from .run import predict


# ----------------------------------------------------------------------------- data

class Samples:
    """The prepared samples (voxels, coordinates) of a FrameSet, read once."""

    def __init__(self, frames):
        self.frames = frames
        self.items = [frames.dataset[i] for i in frames.indices]

    def __len__(self):
        return len(self.items)

    def subset(self, idx):
        """The samples of positions `idx` (read already; nothing is read again)."""
        if list(idx) == list(range(len(self.items))):
            return self
        out = copy.copy(self)
        out.frames = FrameSet(self.frames.dataset, [self.frames.indices[i] for i in idx], self.frames.kind)
        out.items = [self.items[i] for i in idx]
        return out

    def batch(self, idx):
        return load_data_to_device(collate_batch([self.items[i] for i in idx]), "cpu")


def batch_order(num_frames, batch_size, steps, seed):
    """`steps` batches of frame indices: passes over the frames, each a fresh permutation drawn from `seed`."""
    gen = torch.Generator().manual_seed(int(seed))
    stream, batches = [], []
    per_step = min(batch_size, num_frames)
    while len(batches) < steps:
        if len(stream) < per_step:
            stream += torch.randperm(num_frames, generator=gen).tolist()
            continue
        batches.append(stream[:per_step])
        stream = stream[per_step:]
    return batches


# ----------------------------------------------------------------------------- model

class FinetuneNet(torch.nn.Module):
    def __init__(self, modules, head):
        super().__init__()
        self.encoder = torch.nn.ModuleList(modules)
        self.head = head

    def bev(self, batch):
        return encoder_output(self.encoder, batch)["spatial_features"]

    def forward(self, batch):
        return self.head(self.bev(batch))


def build_trainable_encoder(cfg, dataset, ckpt=None, seed=0, logger=None):
    """The encoder modules with gradients on: random init from `seed`, then the checkpoint's encoder weights if
    given."""
    model = build_probe_model(cfg, dataset, seed=seed)
    if ckpt is not None:
        load_probe_encoder(model, ckpt, logger=logger)
    modules = encoder_modules(model)
    for module in modules:
        for param in module.parameters():
            param.requires_grad_(True)
    return modules


def batchnorms(modules):
    return [m for module in modules for m in module.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]


@torch.no_grad()
def encoder_pass(modules, samples, forward, batch_size=2, reestimate_bn=False):
    """[forward(batch)] over `samples` in batches, no gradients; eval mode after. With reestimate_bn the pass runs
    in train mode and leaves each BatchNorm's running statistics at the cumulative average over it."""
    bns = batchnorms(modules)
    saved = [bn.momentum for bn in bns]
    if reestimate_bn:
        for bn in bns:
            bn.reset_running_stats()
            bn.momentum = None
    for module in modules:
        module.train(reestimate_bn)
    out = [forward(samples.batch(range(start, min(start + batch_size, len(samples)))))
           for start in range(0, len(samples), batch_size)]
    for bn, momentum in zip(bns, saved):
        bn.momentum = momentum
    for module in modules:
        module.eval()
    return out


def recalibrate_bn(net, samples, batch_size=2):
    """Running BatchNorm statistics = the cumulative average over `samples` (train mode, no gradients). Returns
    the BEV maps of that pass [N, C, H, W] (BatchNorm on each batch's statistics)."""
    return torch.cat(encoder_pass(net.encoder, samples, net.bev, batch_size, reestimate_bn=True)).float()


def encode_all(net, samples, batch_size=2):
    return torch.cat(encoder_pass(net.encoder, samples, net.bev, batch_size)).float()


def param_groups(net, lr, encoder_lr):
    return [{"params": list(net.head.parameters()), "lr": lr, "name": "head"},
            {"params": [p for p in net.encoder.parameters() if p.requires_grad], "lr": encoder_lr,
             "name": "encoder"}]


def score_held_out(net, train_samples, val_samples, val_truths, grid, class_names, opts):
    """BatchNorm re-estimated on the labelled frames, then the held-out frames scored (eval mode after). Running
    statistics are not used in train mode, so scoring mid-run leaves the training trajectory as it was."""
    recalibrate_bn(net, train_samples, opts.batch_size)
    net.eval()
    val_feats = encode_all(net, val_samples, opts.batch_size)
    return evaluate(predict(net.head, val_feats, grid, top_k=opts.top_k), val_truths, class_names, THRESHOLDS)


def finetune_once(modules, train_samples, train_targets, val_samples, val_truths, grid, class_names, seed, opts,
                  ensure_grid=None):
    """One fine-tuning run; returns the evaluation dict (ap, mean, probe_map) plus losses and timings."""
    start = time.time()
    num_classes = len(class_names)
    seed_global_rngs(seed, libraries=("torch",))
    head = ProbeHead(modules[-1].num_bev_features, num_classes, hidden=opts.hidden,
                     predict_offset=not opts.no_offset, predict_box=not getattr(opts, "no_box", False))
    net = FinetuneNet(modules, head)
    feats = recalibrate_bn(net, train_samples, opts.batch_size)
    if feats.shape[1] != head.conv1.in_channels:
        raise ProbeError(f"the encoder gives {feats.shape[1]} BEV channels, the head expects "
                         f"{head.conv1.in_channels}")
    if ensure_grid is not None:
        grid, train_targets, val_truths = ensure_grid(tuple(feats.shape[-2:]))
    head.set_normalization(feats.mean(dim=(0, 2, 3)), feats.std(dim=(0, 2, 3)))
    del feats
    optimizer = torch.optim.Adam(param_groups(net, opts.lr, opts.encoder_lr))
    base = [g["lr"] for g in optimizer.param_groups]
    order = batch_order(len(train_samples), opts.batch_size, opts.steps, seed)
    symmetries = GridSymmetries(train_samples.frames.dataset) if getattr(opts, "augment", False) else None
    drawn = symmetries and symmetries.draw(len(order), seed)
    losses, curve = [], []
    net.train()
    for step, idx in enumerate(order):
        warm = step < opts.warmup_steps
        decay = 0.5 * (1 + math.cos(math.pi * step / max(len(order), 1)))
        for g, lr in zip(optimizer.param_groups, base):
            g["lr"] = lr * decay
        batch, targets, rows = train_samples.batch(idx), train_targets, idx
        if symmetries:  # the batch and its targets turned / mirrored together
            batch, targets = symmetries.turned(batch, [train_targets[i] for i in idx], drawn[step], grid,
                                               num_classes, opts.min_radius)
            rows = list(range(len(idx)))
        with torch.no_grad() if warm else contextlib.nullcontext():
            bev = net.bev(batch)
        loss = probe_loss(net.head(bev), *batch_targets(targets, rows))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), opts.grad_clip)
        optimizer.step()
        losses.append(float(loss.item()))
        every = getattr(opts, "eval_every", 0) or 0
        if every and (step + 1) % every == 0 and step + 1 < len(order):
            scored = score_held_out(net, train_samples, val_samples, val_truths, grid, class_names, opts)
            curve.append({"step": step + 1, **{k: scored.get(k) for k in ("box_map", "probe_map")}})
            net.train()
    train_seconds = time.time() - start
    result = score_held_out(net, train_samples, val_samples, val_truths, grid, class_names, opts)
    curve.append({"step": len(order), **{k: result.get(k) for k in ("box_map", "probe_map")}})
    result["curve"] = curve
    n = max(1, min(5, len(losses) // 5))
    result["loss_first"] = float(np.mean(losses[:n]))
    result["loss_last"] = float(np.mean(losses[-n:]))
    result["losses"] = losses
    result["train_seconds"] = train_seconds
    result["seconds"] = time.time() - start
    return result
