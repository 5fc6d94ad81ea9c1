"""`tools/probe.py --finetune`: the label-efficiency sweep and the ablations, fine-tuning the encoder.

Sweep (`--compare CKPT --train_frames 2,4,8`): for every number of labelled frames n and seed s, a fine-tuning
run from the checkpoint and one from random init with the same frames, head init, batch order and schedule
(finetune.py). The held-out frames are the same for every n. Per n: each init's mean over seeds and the paired
difference (pre-trained minus random, per seed) with its 95 % t-interval over seeds.

Ablations (`--variant NAME CFG CKPT ...`, one n): every variant's checkpoint and random init under the same
protocol; each variant against random init, and the paper's comparisons (paper_ablations.csv) as paired
differences with their intervals, beside the sign the paper's tables give.
"""
import copy
import time
from pathlib import Path

import numpy as np

from ..config import CHECKOUT_ROOT
from .ablation_table import ablation_table
from .errors import ProbeError
from .features import file_sha256, list_digest
from .finetune import Samples, build_trainable_encoder, finetune_once
from .report import write_json
from .run import ProbeSetup, log
from .sweep_tables import plot_sweep, sweep_report


def parse_frames(text):
    """'2,4,8' -> [2, 4, 8]; None -> [None] (all train frames)."""
    if text is None:
        return [None]
    try:
        values = [int(v) for v in str(text).split(",") if v.strip()]
    except ValueError:
        raise ProbeError(f"--train_frames {text!r}: give integers, e.g. 2,4,8")
    if not values or min(values) < 1:
        raise ProbeError(f"--train_frames {text!r}: positive integers")
    return values


def drawn_frames(available, wanted, seed):
    """`wanted` of range(available) drawn for `seed` (--draw_frames): the first `wanted` of a permutation drawn from
    default_rng(seed), sorted; so a seed's frames at n are among its frames at any larger n. All when too many."""
    if wanted is None or wanted >= available:
        return list(range(available))
    return sorted(np.random.default_rng(seed).permutation(available)[:wanted].tolist())


class FinetuneSetup:
    """Frames, samples and targets of one config for every number of labelled frames: spread evenly over the train
    split (the same frames at every seed), or with opts.draw_frames drawn per seed from the whole train split."""

    def __init__(self, cfg, data_path, opts, points):
        self.cfg, self.opts = cfg, opts
        self.draw = bool(getattr(opts, "draw_frames", False))
        self.setups = {}
        for n in ([None] if self.draw else points):
            o = copy.copy(opts)
            o.train_frames = n
            self.setups[n] = ProbeSetup(cfg, data_path, o)
        first = next(iter(self.setups.values()))
        self.class_names, self.grid = first.class_names, first.grid
        self.val_samples = Samples(first.val)
        self.val_ids = [first.val.frame_id(k) for k in range(len(first.val))]
        self.train_samples = {n: Samples(s.train) for n, s in self.setups.items()}
        for n, s in self.setups.items():
            if [s.val.frame_id(k) for k in range(len(s.val))] != self.val_ids:
                raise ProbeError("the held-out frames differ between points")

    def frames(self, n, seed):
        """(setup, indices into its train frames) of the run at n labelled frames and `seed`."""
        if not self.draw:
            setup = self.setups[n]
            return setup, list(range(len(setup.train)))
        setup = self.setups[None]
        return setup, drawn_frames(len(setup.train), n, seed)

    def ensure_grid(self, setup, idx):
        def check(shape):
            if shape != (setup.grid.height, setup.grid.width):
                setup.fit_grid(shape)
            return setup.grid, [setup.train_targets[i] for i in idx], setup.val_truths
        return check

    def run(self, n, seed, ckpt=None, encoder_lr=None, steps=None):
        setup, idx = self.frames(n, seed)
        samples = self.train_samples[None if self.draw else n].subset(idx)
        modules = build_trainable_encoder(self.cfg, setup.train.dataset, ckpt=ckpt, seed=seed)
        opts = copy.copy(self.opts)
        rate = encoder_lr if encoder_lr is not None else self.opts.encoder_lr
        if isinstance(rate, (list, tuple)):
            if len(rate) != 1:
                raise ProbeError(f"--encoder_lr {rate}: the ablations run at one encoder lr")
            rate = rate[0]
        opts.encoder_lr = rate
        opts.steps = steps or self.opts.steps
        result = finetune_once(modules, samples, [setup.train_targets[i] for i in idx], self.val_samples,
                               setup.val_truths, setup.grid, self.class_names, seed, opts,
                               ensure_grid=self.ensure_grid(setup, idx))
        result.update(train_frames=len(idx), seed=seed, train_frame_ids=[setup.train.frame_id(k) for k in idx])
        return result


def _record(result, init, label=None):
    out = {"init": init, "train_frames": result["train_frames"], "seed": result["seed"],
           "probe_map": result["probe_map"],
           "ap": {name: {str(t): v for t, v in aps.items()} for name, aps in result["ap"].items()},
           "mean": {str(t): v for t, v in result["mean"].items()},
           "loss_first": result["loss_first"], "loss_last": result["loss_last"],
           "loss_curve": [round(v, 4) for v in result.get("losses", [])], "score_curve": result.get("curve", []),
           "seconds": round(result["seconds"], 2), "train_frame_ids": result["train_frame_ids"]}
    if "box_map" in result:
        out.update(box_map=result["box_map"], box_ap=dict(result["box_ap"]), box_iou=dict(result["box_iou"]),
                   box_errors=dict(result.get("box_errors", {})))
    if label is not None:
        out["variant"] = label
    return out


def sweep_arms(opts, ckpt):
    """The (init, checkpoint, encoder lr, steps) of every run per point and seed: with opts.best_encoder_lr (the
    validation's choice) the pre-trained init at its rate and random init at that rate and at its own (with its
    own steps when the choice names them); else every init at every rate of opts.encoder_lr."""
    inits = [(init, path) for init, path in (("pretrained", ckpt), ("random", None))
             if init in getattr(opts, "inits", "pretrained,random").split(",")]
    best = getattr(opts, "best_encoder_lr", None)
    if best:
        mine = (best["pretrained"], opts.steps)
        wanted = {"pretrained": [mine], "random": list(dict.fromkeys(
            [mine, (best["random"], best.get("random_steps") or opts.steps)]))}
        return [(init, path, rate, steps) for init, path in inits for rate, steps in wanted[init]]
    return [(init, path, rate, opts.steps) for init, path in inits for rate in opts.encoder_lr]


def run_sweep(cfg, data_path, ckpt, opts, seeds):
    points = parse_frames(opts.train_frames)
    setup = FinetuneSetup(cfg, data_path, opts, points)
    first = next(iter(setup.setups.values()))
    drawn = "drawn per seed" if setup.draw else "spread evenly"
    arms = sweep_arms(opts, ckpt)
    log(f"fine-tune sweep: labelled frames from {first.data_cfg.DATA_PATH} ({points} {drawn}, of "
        f"{len(first.train.dataset.infos)} train-split frames), {len(setup.val_samples)} held-out frames, BEV "
        f"{setup.grid.height} x {setup.grid.width}; {opts.steps} steps of {opts.batch_size} frames, head lr {opts.lr}, "
        f"encoder lr {sorted({a[2] for a in arms})}, {opts.warmup_steps} head-only warm-up steps"
        f"{', grid symmetries as augmentation' if getattr(opts, 'augment', False) else ''}; seeds {seeds}")
    records = []
    start = time.time()
    for n in points:
        for seed in seeds:
            for init, path, rate, steps in arms:
                r = _record(setup.run(n, seed, ckpt=path, encoder_lr=rate, steps=steps), init)
                r.update(point=n, encoder_lr=rate, steps=steps)
                records.append(r)
                box = f"box_map {r['box_map']:.4f} " if "box_map" in r else ""
                log(f"  frames {r['train_frames']:>3d} seed {seed} {init:<10s} encoder lr {rate:g}, {steps} steps {box}"
                    f"probe_map {r['probe_map']:.4f} (loss {r['loss_first']:.2f} -> {r['loss_last']:.2f}, "
                    f"{r['seconds']:.0f} s)")
    table, summary, _ = sweep_report(records, seeds, setup.class_names, getattr(opts, "best_encoder_lr", None))
    log("")
    log(table)
    if {a[0] for a in arms} != {"pretrained", "random"}:
        summary = None
        log(f"{arms[0][0]} init only: join this file with the other init's by --report for the paired table")
    seconds = time.time() - start
    log(f"time: {seconds:.0f} s for {len(records)} fine-tuning runs")
    payload = {"kind": "finetune_sweep", "ckpt": ckpt, "seeds": seeds, "held_out_frames": setup.val_ids,
               "provenance": sweep_provenance(setup, data_path, ckpt, opts), "args": vars(opts),
               "summary": summary, "runs": records, "seconds": seconds}
    if opts.json:
        write_json(opts.json, payload)
        log(f"wrote {opts.json}")
    if opts.plot and summary:
        metric = next(iter(summary))
        rows = next(iter(summary[metric].values()))
        plot_sweep(rows, opts.plot, f"{metric}; {len(seeds)} seeds per point; {len(setup.val_samples)} held-out "
                                    f"frames; {opts.steps} steps per run; checkpoint {Path(ckpt).name}")
        log(f"wrote {opts.plot}")
    return payload


def sweep_provenance(setup, data_path, ckpt, opts):
    """What a joined table must share: the checkpoint's SHA-256, the labelled and held-out data paths and digests
    of their frame lists."""
    first = next(iter(setup.setups.values()))
    labelled = [first.train.frame_id(k) for k in range(len(first.train))]
    return {"ckpt_sha256": file_sha256(ckpt) if ckpt else None, "labelled_data": portable_path(data_path),
            "held_out_data": portable_path(opts.val_data or data_path),
            "labelled_frames_digest": list_digest(labelled), "held_out_frames_digest": list_digest(setup.val_ids)}


def portable_path(path):
    """A data path as run files keep it: relative to the checkout when inside it, else absolute."""
    resolved = Path(path).resolve()
    try:
        return str(resolved.relative_to(CHECKOUT_ROOT.resolve()))
    except ValueError:
        return str(resolved)


# ----------------------------------------------------------------------------- ablations

def run_ablations(base_cfg, data_path, variants, opts, seeds, load_cfg):
    """variants: [(name, cfg_file, ckpt)]; random init is built from `base_cfg`."""
    points = parse_frames(opts.train_frames)
    if len(points) != 1:
        raise ProbeError("--variant: give one --train_frames value (the ablations run at one point)")
    n = points[0]
    setups = {"random": FinetuneSetup(base_cfg, data_path, opts, points)}
    for name, cfg_file, _ in variants:
        setups[name] = FinetuneSetup(load_cfg(cfg_file), data_path, opts, points)
        if setups[name].val_ids != setups["random"].val_ids:
            raise ProbeError(f"variant {name}: other held-out frames")
    frames = f"{n} labelled frames drawn per seed" if setups["random"].draw else \
        f"{len(setups['random'].train_samples[n])} labelled frames"
    log(f"ablations: {frames}, {len(setups['random'].val_samples)} "
        f"held-out frames, {opts.steps} steps, seeds {seeds}, variants {[v[0] for v in variants]} + random")
    records = []
    start = time.time()
    for seed in seeds:
        for name, _, ckpt in list(variants) + [("random", None, None)]:
            r = _record(setups[name].run(n, seed, ckpt=ckpt), "random" if ckpt is None else "pretrained", name)
            records.append(r)
            log(f"  seed {seed} {name:<14s} probe_map {r['probe_map']:.4f} ({r['seconds']:.0f} s)")
    table, summary = ablation_table(records, [v[0] for v in variants], seeds)
    log("")
    log(table)
    seconds = time.time() - start
    log(f"time: {seconds:.0f} s for {len(records)} fine-tuning runs")
    payload = {"kind": "finetune_ablations", "variants": [list(v) for v in variants], "seeds": seeds,
               "held_out_frames": setups["random"].val_ids, "args": vars(opts), "summary": summary,
               "runs": records, "seconds": seconds}
    if opts.json:
        write_json(opts.json, payload)
        log(f"wrote {opts.json}")
    return payload
