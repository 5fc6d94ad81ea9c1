"""The frozen-encoder probe protocol (its command line: cli.py).

Per seed s (S, S+1, ..., S+K-1): the head is initialised and its batches ordered from s; a random encoder is
drawn from s too (so the random row's spread includes the spread of random inits), while a checkpoint's encoder is
the same for every seed. Both encoders see the same frames and the same head. With --compare the table also
holds the paired difference (pre-trained minus random, per seed), and the last line is the pre-trained
encoder's `probe_map` (mean over classes and over the 1 m and 2 m thresholds).
"""
import time

import numpy as np
import torch

from ..defaults import ENCODER_STRIDES
from ..geometry import BevCells
from ..processor.sample_rng import seed_global_rngs
from .features import (build_probe_model, config_digest, encoder_modules, extract_features,
                       file_digest, frame_boxes, freeze, load_probe_encoder, open_frames, probe_data_config)
from .head import ProbeHead, batch_targets, probe_loss
from .metrics import THRESHOLDS, decode_peaks, evaluate
from .stats import mean_interval
from .targets import build_targets


def log(message):
    print(message, flush=True)


# ----------------------------------------------------------------------------- protocol pieces

def frame_targets(frames, grid, class_names, min_radius=1, min_points=1):
    out = []
    for k in range(len(frames)):
        boxes, labels = frame_boxes(frames, k, class_names, min_points)
        out.append(build_targets(grid, boxes, labels, len(class_names), min_radius))
    return out


def truths_of(targets, num_classes):
    """Per frame, per class, the true boxes [G, 7] (x, y, z, l, w, h, heading; metres)."""
    return [[t.boxes[t.centers[:, 0] == c] for c in range(num_classes)] for t in targets]


def train_head(features, targets, num_classes, seed, epochs=40, lr=1e-3, batch_size=4, hidden=64,
               predict_offset=True, predict_box=False):
    """A ProbeHead trained on cached features [N, C, H, W]; returns (head, per-epoch mean losses)."""
    seed_global_rngs(seed, libraries=("torch",))
    head = ProbeHead(features.shape[1], num_classes, hidden=hidden, predict_offset=predict_offset,
                     predict_box=predict_box)
    head.set_normalization(features.mean(dim=(0, 2, 3)), features.std(dim=(0, 2, 3)))
    optimizer = torch.optim.Adam(head.parameters(), lr=lr)
    order_gen = torch.Generator().manual_seed(seed)
    history = []
    head.train()
    for _ in range(epochs):
        order = torch.randperm(len(features), generator=order_gen)
        losses = []
        for start in range(0, len(order), batch_size):
            idx = order[start:start + batch_size]
            loss = probe_loss(head(features[idx]), *batch_targets(targets, idx.tolist()))
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            losses.append(loss.item())
        history.append(float(np.mean(losses)))
    head.eval()
    return head, history


@torch.no_grad()
def predict(head, features, grid, top_k=50, batch_size=8):
    preds = []
    for start in range(0, len(features), batch_size):
        logits, offset, box = head(features[start:start + batch_size])
        scores = torch.sigmoid(logits)
        for b in range(len(scores)):
            preds.append(decode_peaks(scores[b], grid, None if offset is None else offset[b], top_k=top_k,
                                      box=None if box is None else box[b]))
    return preds


def probe_once(train_feats, train_targets, val_feats, val_truths, grid, class_names, seed, opts):
    head, history = train_head(train_feats, train_targets, len(class_names), seed, epochs=opts.epochs, lr=opts.lr,
                               batch_size=opts.batch_size, hidden=opts.hidden, predict_offset=not opts.no_offset,
                               predict_box=not getattr(opts, "no_box", False))
    result = evaluate(predict(head, val_feats, grid, top_k=opts.top_k), val_truths, class_names, THRESHOLDS)
    result["loss_first_epoch"], result["loss_last_epoch"] = history[0], history[-1]
    return result


# ----------------------------------------------------------------------------- encoders

class ProbeSetup:
    """Config, frames, targets and grid shared by every encoder of one probe run."""

    def __init__(self, cfg, data_path, opts):
        self.cfg = cfg
        self.opts = opts
        self.class_names = list(opts.classes.split(",")) if opts.classes else list(cfg.CLASS_NAMES)
        self.data_cfg = probe_data_config(cfg.DATA_CONFIG, data_path)
        self.train, self.val = open_frames(self.data_cfg, opts.train_frames, opts.val_frames, opts.val_data)
        self.stride = ENCODER_STRIDES[cfg.MODEL.BACKBONE_3D.NAME]
        self.fit_grid(None)
        self.counts = {name: (int(sum((t.centers[:, 0] == c).sum() for t in self.train_targets)),
                              int(sum((t.centers[:, 0] == c).sum() for t in self.val_targets)))
                       for c, name in enumerate(self.class_names)}
        self.feature_seconds = 0.0
        self.head_seconds = 0.0

    def encoder(self, ckpt=None, seed=0):
        """(frozen model, cache key) for a checkpoint, or a random init drawn from `seed`."""
        model = build_probe_model(self.cfg, self.train.dataset, seed=seed)
        if ckpt is not None:
            load_probe_encoder(model, ckpt, logger=log)
            key = "ckpt-" + file_digest(ckpt)
        else:
            key = f"random-seed{seed}"
        key += "-" + config_digest(self.cfg.MODEL, self.data_cfg)
        return freeze(model).to(self.device), key

    @property
    def device(self):
        return getattr(self.opts, "device", None) or "cpu"

    def features(self, model, key):
        start = time.time()
        modules = encoder_modules(model)
        train = extract_features(modules, self.train, self.opts.cache_dir, key, device=self.device)
        val = extract_features(modules, self.val, self.opts.cache_dir, key, device=self.device)
        self.feature_seconds += time.time() - start
        if train.shape[-2:] != (self.grid.height, self.grid.width):
            self.fit_grid(tuple(train.shape[-2:]))
        return train, val

    def fit_grid(self, shape):
        """The grid (of `shape` (H, W) as the encoder's map has it, else geometry's) and the targets on it."""
        ds = self.train.dataset
        self.grid = BevCells.of(ds.point_cloud_range, ds.voxel_size, self.stride, shape=shape, dtype=np.float64)
        self.train_targets = frame_targets(self.train, self.grid, self.class_names, self.opts.min_radius,
                                           self.opts.min_points)
        self.val_targets = frame_targets(self.val, self.grid, self.class_names, self.opts.min_radius,
                                         self.opts.min_points)
        self.val_truths = truths_of(self.val_targets, len(self.class_names))

    def probe(self, train_feats, val_feats, seed):
        start = time.time()
        result = probe_once(train_feats, self.train_targets, val_feats, self.val_truths, self.grid, self.class_names,
                            seed, self.opts)
        self.head_seconds += time.time() - start
        return result


def run_encoder(setup, ckpt, seeds):
    """Per-seed results of one encoder: a checkpoint (features once) or random inits (one per seed)."""
    results = []
    if ckpt is not None:
        model, key = setup.encoder(ckpt=ckpt)
        train, val = setup.features(model, key)
        for seed in seeds:
            results.append(setup.probe(train, val, seed))
            log(f"  seed {seed}: probe_map {results[-1]['probe_map']:.4f}")
        return results
    for seed in seeds:
        model, key = setup.encoder(seed=seed)
        train, val = setup.features(model, key)
        results.append(setup.probe(train, val, seed))
        log(f"  seed {seed}: probe_map {results[-1]['probe_map']:.4f}")
    return results


# ----------------------------------------------------------------------------- report

def _cell(values, signed=False):
    mean, std, _, _ = mean_interval(values)
    if np.isnan(mean):
        return f"{'n/a':>15s}"
    text = f"{mean:+.3f}" if signed else f"{mean:.3f}"
    return f"{text} ± {std:.3f}".rjust(15)


def summarize(results):
    """{key: per-seed values} for each class and threshold, the means and probe_map."""
    out = {}
    names = list(results[0]["ap"])
    for name in names:
        for t in THRESHOLDS:
            out[(name, t)] = [r["ap"][name][t] for r in results]
    for t in THRESHOLDS:
        out[("mean", t)] = [r["mean"][t] for r in results]
    out["probe_map"] = [r["probe_map"] for r in results]
    return out


def format_table(setup, rows, seeds):
    """rows: list of (label, summary, signed)."""
    lines = []
    width = max([len(name) for name in setup.class_names] + [5]) + 2
    head = f"{'encoder':<12s}{'class':<{width}s}{'train':>7s}{'val':>6s}" + "".join(
        f"{f'AP@{t:g}m':>17s}" for t in THRESHOLDS) + f"{'mean':>17s}"
    lines.append(head)
    lines.append("-" * len(head))
    for label, summary, signed in rows:
        for name in setup.class_names:
            n_train, n_val = setup.counts[name]
            aps = [summary[(name, t)] for t in THRESHOLDS]
            per_seed_mean = np.nanmean(np.asarray(aps, dtype=np.float64), axis=0) if n_val else [float("nan")]
            lines.append(f"{label:<12s}{name:<{width}s}{n_train:>7d}{n_val:>6d}"
                         + "".join(f"  {_cell(v, signed)}" for v in aps) + f"  {_cell(per_seed_mean, signed)}")
        lines.append(f"{label:<12s}{'mean':<{width}s}{'':>7s}{'':>6s}"
                     + "".join(f"  {_cell(summary[('mean', t)], signed)}" for t in THRESHOLDS)
                     + f"  {_cell(summary['probe_map'], signed)}")
        lines.append("")
    lines.append(f"mean ± std over {len(seeds)} seed(s) {list(seeds)}; 'mean' column = (AP@1m + AP@2m) / 2; "
                 "classes without held-out boxes are n/a and left out of the means")
    return "\n".join(lines)


def paired_difference(a, b):
    return {key: [x - y for x, y in zip(a[key], b[key])] for key in a}
