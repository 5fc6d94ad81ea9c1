"""`tools/probe.py --diagnose`: what a pre-trained encoder brings to fine-tuning, in numbers.

1. BatchNorm statistics. A pre-trained encoder's running statistics come from masked inputs (the masked cells'
   voxels carry the point token); fine-tuning feeds unmasked frames. Per BatchNorm layer, the statistics of the
   labelled frames are re-estimated twice (cumulative average in train mode, no gradients, as the fine-tuning
   probe does), once masked as in pre-training and once unmasked, and compared with the checkpoint's:
   `shift` = the channels' mean of |mu - mu_ckpt| / sigma_ckpt, `var` = the channels' median of
   sigma^2 / sigma_ckpt^2 (1 and 0 where they agree).
2. Feature scale per class. With the statistics of the unmasked labelled frames (where fine-tuning starts), the
   BEV map of every labelled frame; per class the RMS over channels of the feature at the cells of box centres,
   divided by the RMS at every occupied cell (> 1: the class stands out of the map), for the checkpoint's encoder
   and a random one (seed 0).
"""
import numpy as np
import torch

from ..datasets.dataset import collate_batch
from ..engine.trainer import load_data_to_device
from .errors import ProbeError
from .features import encoder_output, probe_data_config, waymo_split
from .finetune import Samples, batchnorms, build_trainable_encoder, encoder_pass


class _MaskedFrames:
    """The labelled frames through the pre-training pipeline (masking kept; no augmentation, no shuffling)."""

    def __init__(self, cfg, frames):
        if frames.kind != "waymo":
            raise ProbeError("--diagnose reads processed-Waymo layouts (also the demo scenes) only")
        data_cfg = probe_data_config(cfg.DATA_CONFIG, frames.dataset.dataset_cfg.DATA_PATH, keep_masking=True)
        dataset = waymo_split(data_cfg, "train")
        wanted = {frames.frame_id(k) for k in range(len(frames))}
        self.items = [dataset[i] for i, info in enumerate(dataset.infos) if str(info.get("frame_id")) in wanted]
        if not self.items or "voxel_masked" not in self.items[0]:
            raise ProbeError("--diagnose: the config's masking step gave no masked frames")

    def __len__(self):
        return len(self.items)

    def batch(self, idx):
        return load_data_to_device(collate_batch([self.items[i] for i in idx]), "cpu")


def _bn_names(modules):
    return [f"{type(module).__name__}.{name}" for module in modules for name, m in module.named_modules()
            if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]


def _running(modules):
    return [(bn.running_mean.double().clone(), bn.running_var.double().clone()) for bn in batchnorms(modules)]


def reestimate(modules, samples, batch_size=2):
    """Each BatchNorm's cumulative-average statistics over `samples` (the modules' own are restored after)."""
    saved = _running(modules)
    modes = [[m.training for m in module.modules()] for module in modules]
    encoder_pass(modules, samples, lambda batch: encoder_output(modules, batch, masked=True), batch_size,
                 reestimate_bn=True)
    stats = _running(modules)
    set_stats(modules, saved)
    for module, flags in zip(modules, modes):
        for m, flag in zip(module.modules(), flags):
            m.training = flag
    return stats


def compare_stats(reference, other, eps=1e-5):
    """Per layer (shift, var) of `other` against `reference`: lists of (mean, var) float64 tensors."""
    rows = []
    for (mu0, var0), (mu1, var1) in zip(reference, other):
        sigma0 = torch.sqrt(var0 + eps)
        rows.append((float(((mu1 - mu0).abs() / sigma0).mean()), float(((var1 + eps) / (var0 + eps)).median())))
    return rows


def bev_maps(modules, samples, batch_size=2):
    def bev(batch):
        return encoder_output(modules, batch, masked=True)["spatial_features"]
    maps = encoder_pass(modules, samples, bev, batch_size)
    return torch.cat(maps).double()


def class_contrast(maps, targets, num_classes):
    """Per class: RMS over channels at its box-centre cells / RMS at every occupied (non-zero) cell; the
    number of centres."""
    rms = maps.pow(2).mean(dim=1).sqrt()                    # [N, H, W]
    occupied = rms[rms > 0].mean()
    out = []
    for c in range(num_classes):
        values = [rms[n, iy, ix] for n, t in enumerate(targets) for cls, iy, ix in t.centers if cls == c]
        out.append((float(torch.stack(values).mean() / occupied) if values else float("nan"), len(values)))
    return out


def diagnose(cfg, setup, ckpt):
    """Both reports as (text, dict) for the checkpoint `ckpt` and the labelled frames of `setup`."""
    unmasked = Samples(setup.train)
    masked = _MaskedFrames(cfg, setup.train)
    modules = build_trainable_encoder(cfg, setup.train.dataset, ckpt=ckpt, seed=0)
    names = _bn_names(modules)
    ckpt_stats = _running(modules)
    masked_rows = compare_stats(ckpt_stats, reestimate(modules, masked))
    unmasked_stats = reestimate(modules, unmasked)
    unmasked_rows = compare_stats(ckpt_stats, unmasked_stats)
    lines = [f"BatchNorm statistics of {len(unmasked)} labelled frames against the checkpoint's (shift = mean "
             "|mu - mu_ckpt| / sigma_ckpt, var = median sigma^2 / sigma_ckpt^2)",
             f"{'layer':<44s} {'masked shift':>12s} {'var':>6s} {'unmasked shift':>14s} {'var':>6s}"]
    for name, (ms, mv), (us, uv) in zip(names, masked_rows, unmasked_rows):
        lines.append(f"{name:<44s} {ms:>12.3f} {mv:>6.2f} {us:>14.3f} {uv:>6.2f}")
    (ms, mv), (us, uv) = np.mean(masked_rows, axis=0), np.mean(unmasked_rows, axis=0)
    lines.append(f"{'mean over layers':<44s} {ms:>12.3f} {mv:>6.2f} {us:>14.3f} {uv:>6.2f}")
    set_stats(modules, unmasked_stats)
    contrast = {"pretrained": class_contrast(bev_maps(modules, unmasked), setup.train_targets, len(setup.class_names))}
    random_modules = build_trainable_encoder(cfg, setup.train.dataset, ckpt=None, seed=0)
    set_stats(random_modules, reestimate(random_modules, unmasked))
    contrast["random"] = class_contrast(bev_maps(random_modules, unmasked), setup.train_targets,
                                        len(setup.class_names))
    lines += ["", "feature RMS at box centres / RMS at occupied cells (BEV map, statistics of the unmasked frames)",
              f"{'encoder':<12s}" + "".join(f"{name:>14s}" for name in setup.class_names)]
    for label, values in contrast.items():
        lines.append(f"{label:<12s}" + "".join(f"{v:>9.3f} ({n:>2d})" for v, n in values))
    report = {"layers": names, "masked": masked_rows, "unmasked": unmasked_rows, "contrast": contrast}
    return "\n".join(lines), report


def set_stats(modules, stats):
    """Set each BatchNorm's running statistics to `stats` (as `reestimate` returns them)."""
    for bn, (mu, var) in zip(batchnorms(modules), stats):
        bn.running_mean.copy_(mu.to(bn.running_mean.dtype))
        bn.running_var.copy_(var.to(bn.running_var.dtype))
