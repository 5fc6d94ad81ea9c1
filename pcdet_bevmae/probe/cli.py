"""`tools/probe.py`'s command line; the protocol and the meaning of each number are in run.py (frozen),
finetune.py and study.py (--finetune).

    python tools/probe.py --cfg_file CFG --data DATA_PATH (--ckpt CKPT | --random | --compare CKPT)
                          [--train_frames N --val_frames M --epochs E --seed S --seeds K] [--set KEY VALUE ...]
"""
import argparse
import json
import sys
import time
from pathlib import Path

from ..config import project_root
from ..version import __version__
from ..checkpoints.files import CheckpointError
from . import report
from .errors import ProbeError
from .run import ProbeSetup, format_table, log, paired_difference, run_encoder, summarize
from .stats import nan_mean


# The frozen probe's default frames: its BEV maps stay in memory (a Waymo map, 256 x 188 x 188 float32, is ~36 MB).
FROZEN_TRAIN_FRAMES, FROZEN_VAL_FRAMES = 200, 100


def build_parser():
    parser = argparse.ArgumentParser(description="Probe a frozen BEV-MAE encoder with a small center-heatmap head "
                                                 "(pre-trained vs random init)")
    parser.add_argument("--cfg_file", required=True, help="the pre-training config (model, geometry, features)")
    parser.add_argument("--data", default=None, help="DATA_PATH of labelled frames (default: the config's)")
    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--ckpt", default=None, help="probe the encoder of this checkpoint")
    which.add_argument("--random", action="store_true", help="probe a randomly initialised encoder")
    which.add_argument("--compare", default=None, metavar="CKPT", help="probe CKPT and random init side by side")
    parser.add_argument("--train_frames", default=None,
                        help=f"frames training the head, spread evenly (frozen probe: default {FROZEN_TRAIN_FRAMES}, "
                             "'all' for every frame: a Waymo BEV map is ~36 MB in memory); with --finetune a list, "
                             "e.g. 2,4,8,16,32 (default all)")
    parser.add_argument("--val_frames", default=None,
                        help=f"held-out frames, spread evenly (frozen probe: default {FROZEN_VAL_FRAMES}, 'all' for "
                             "every frame; --finetune: default all)")
    parser.add_argument("--device", default=None,
                        help="where the frozen probe's encoder runs (default: cuda when torch sees a GPU, else cpu); "
                             "the fine-tuning probe runs on the CPU")
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument("--val_data", default=None,
                        help="take the held-out frames from every split of this DATA_PATH instead (e.g. scenes "
                             "generated with another seed); the head then trains on --data's train split")
    parser.add_argument("--epochs", type=int, default=40, help="head training epochs")
    parser.add_argument("--seed", type=int, default=0, help="first seed")
    parser.add_argument("--seeds", type=int, default=1, help="number of seeds (seed, seed + 1, ...)")
    parser.add_argument("--lr", type=float, default=1e-3, help="head learning rate (Adam)")
    parser.add_argument("--batch_size", type=int, default=4)
    parser.add_argument("--hidden", type=int, default=64, help="head hidden channels")
    parser.add_argument("--min_radius", type=int, default=1, help="smallest Gaussian window half-size, cells")
    parser.add_argument("--min_points", type=int, default=1, help="drop boxes with fewer lidar points")
    parser.add_argument("--top_k", type=int, default=50, help="peaks kept per class and frame")
    parser.add_argument("--no_offset", action="store_true", help="no sub-cell offset head (peaks at cell centers)")
    parser.add_argument("--no_box", action="store_true",
                        help="no box code (z, size, heading) in the head: centre-distance AP only, no box AP")
    parser.add_argument("--classes", default=None, help="comma-separated classes to probe (default CLASS_NAMES)")
    parser.add_argument("--cache_dir", default=None, help="keep BEV features as .npy here (default: in memory)")
    parser.add_argument("--json", default=None, help="also write the results to this file")
    parser.add_argument("--diagnose", action="store_true",
                        help="with --ckpt: BatchNorm statistics of masked and unmasked labelled frames against the "
                             "checkpoint's, and the feature scale per class (pcdet_bevmae/probe/diagnose.py)")
    add_finetune_arguments(parser)
    parser.add_argument("--set", dest="set_cfgs", default=None, nargs=argparse.REMAINDER,
                        help="override config keys: --set A.B 1 C.D '[1, 2]' (must come last)")
    return parser


def add_finetune_arguments(parser):
    tune = parser.add_argument_group("fine-tuning (--finetune; see pcdet_bevmae/probe/finetune.py)")
    tune.add_argument("--finetune", action="store_true",
                      help="train the encoder with the head (default: frozen encoder, cached features)")
    tune.add_argument("--draw_frames", action="store_true",
                      help="draw the labelled frames per seed from the whole train split (seed s: the first n of a "
                           "permutation drawn from s, the same for both inits); default: n spread evenly, the same "
                           "frames at every seed")
    tune.add_argument("--inits", default="pretrained,random", choices=["pretrained,random", "pretrained", "random"],
                      help="the sweep's inits: both (default), or one of them, to run the two in separate processes "
                           "and join their JSON files with --report")
    tune.add_argument("--steps", type=int, default=60, help="optimizer steps per run, the same for every point")
    tune.add_argument("--encoder_lr", default=None,
                      help="encoder learning rate, or a comma-separated grid (every init runs at each rate; --report "
                           "then chooses per init on these held-out frames); default --lr / 10")
    tune.add_argument("--best_encoder_lr", default=None, metavar="pretrained=LR,random=LR[,random_steps=N]",
                      help="the encoder lrs a validation grid chose per init (its --report prints this): the "
                           "pre-trained init runs at its rate, random init at both, for the 'same rate' and "
                           "'each at its best' tables; random_steps=N gives random init's own run at its rate N "
                           "steps (a longer schedule chosen on validation); overrides --encoder_lr")
    tune.add_argument("--eval_every", type=int, default=0, metavar="K",
                      help="also score the held-out frames every K steps (the run's 'curve' in --json: does the "
                           "score still rise?); the training itself is unchanged")
    tune.add_argument("--augment", action="store_true",
                      help="each step turns / mirrors its batch and targets by one of the eight symmetries of the "
                           "square BEV grid, drawn per step from the seed (pcdet_bevmae/probe/augment.py)")
    tune.add_argument("--warmup_steps", type=int, default=0, help="first steps train the head alone")
    tune.add_argument("--grad_clip", type=float, default=10.0, help="gradient norm clip")
    tune.add_argument("--plot", default=None, help="sweep: write the probe_map-vs-frames PNG here")
    tune.add_argument("--report", nargs="+", default=None, metavar="JSON",
                      help="print one table from the --json files of runs split over processes (seeds or points); "
                           "no training")
    tune.add_argument("--variant", nargs=3, action="append", default=None, metavar=("NAME", "CFG", "CKPT"),
                      help="ablations: a pre-training variant (its config and checkpoint), repeated; compared "
                           "with each other and with random init at one --train_frames value")


def load_cfg(args):
    from ..schema import load_config_or_exit

    return load_config_or_exit(args.cfg_file, args.set_cfgs)


def resolve_data(args, cfg, path=None):
    from ..datasets import resolve_data_path

    return resolve_data_path(path or args.data or cfg.DATA_CONFIG.DATA_PATH, project_root(args.cfg_file))


def frame_limits(args, frozen):
    """--train_frames / --val_frames: 'all' -> None (every frame); the frozen probe's caps when not given."""
    def one(value, cap, name):
        if value is None:
            return cap if frozen else None
        if str(value).lower() == "all":
            return None
        if frozen or name == "--val_frames":
            try:
                number = int(value)
            except ValueError:
                raise SystemExit(f"{name} {value!r}: one integer or 'all' (a list needs --finetune)")
            if number < 1:
                raise SystemExit(f"{name} {value!r}: at least 1")
            return number
        return value
    args.train_frames = one(args.train_frames, FROZEN_TRAIN_FRAMES, "--train_frames")
    args.val_frames = one(args.val_frames, FROZEN_VAL_FRAMES, "--val_frames")


def pick_device(name):
    import torch

    if name is None:
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise SystemExit(f"--device {name}: torch sees no GPU here (torch {torch.__version__}); use --device cpu")
    return name


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    if "--report" in argv:
        return report.main(argv)
    args = build_parser().parse_args(argv)
    if args.seeds < 1 or args.epochs < 1:
        raise SystemExit("--seeds and --epochs must be positive")
    frame_limits(args, frozen=not (args.finetune or args.variant))
    args.device = pick_device(args.device)
    cfg = load_cfg(args)
    seeds = list(range(args.seed, args.seed + args.seeds))
    if args.diagnose:
        return diagnose_main(args, cfg)
    if args.finetune or args.variant:
        return finetune_main(args, cfg, seeds)
    return frozen_main(args, cfg, seeds)


def frozen_main(args, cfg, seeds):
    """The frozen probe (run.py): features once per encoder, a head per seed."""
    start = time.time()
    try:
        if args.val_data:
            args.val_data = str(resolve_data(args, cfg, args.val_data))
        setup = ProbeSetup(cfg, resolve_data(args, cfg), args)
    except (ProbeError, FileNotFoundError, ValueError) as err:
        raise SystemExit(f"probe: {err}")
    grid = setup.grid
    held = f" (from {args.val_data})" if args.val_data else ""
    log(f"probe: {setup.data_cfg.DATA_PATH} ({setup.train.kind}), {len(setup.train)} train / {len(setup.val)} "
        f"held-out frames{held}, BEV {grid.height} x {grid.width} cells of {grid.cell_x:.2f} m, classes "
        f"{setup.class_names}; head 2 x conv3x3 (-> {args.hidden} -> {len(setup.class_names)} heatmaps"
        f"{'' if args.no_offset else ' + 2 offsets'}), {args.epochs} epochs, seeds {seeds}")

    runs = []
    try:
        if args.compare or args.ckpt:
            ckpt = args.compare or args.ckpt
            log(f"pre-trained encoder {ckpt}")
            runs.append(("pretrained", run_encoder(setup, ckpt, seeds)))
        if args.compare or args.random:
            log("random-init encoder")
            runs.append(("random", run_encoder(setup, None, seeds)))
    except (ProbeError, CheckpointError, FileNotFoundError) as err:
        raise SystemExit(f"probe: {err}")

    summaries = [(label, summarize(results), False) for label, results in runs]
    rows = list(summaries)
    if len(summaries) == 2:
        rows.append(("difference", paired_difference(summaries[0][1], summaries[1][1]), True))
    log("")
    log(format_table(setup, rows, seeds))
    log(f"time: features {setup.feature_seconds:.0f} s, heads {setup.head_seconds:.0f} s, "
        f"total {time.time() - start:.0f} s")
    if args.json:
        payload = {"seeds": seeds, "train_frames": len(setup.train), "val_frames": len(setup.val),
                   "counts": setup.counts, "args": vars(args),
                   "results": {label: [_jsonable(r) for r in results] for label, results in runs}}
        Path(args.json).write_text(json.dumps(payload, indent=2, default=str) + "\n")
    final = {label: summary for label, summary, _ in rows}
    if "difference" in final:
        log(f"probe_map_random={nan_mean(final['random']['probe_map']):.4f}")
        log(f"probe_map_difference={nan_mean(final['difference']['probe_map']):+.4f}")
    log(f"probe_map={nan_mean(rows[0][1]['probe_map']):.4f}")
    return {label: results for label, results in runs}


def diagnose_main(args, cfg):
    from .diagnose import diagnose

    if not args.ckpt:
        raise SystemExit("--diagnose reports on one checkpoint: give --ckpt CKPT")
    try:
        args.train_frames = None if args.train_frames is None else int(args.train_frames)
        setup = ProbeSetup(cfg, resolve_data(args, cfg), args)
        text, report = diagnose(cfg, setup, args.ckpt)
    except (ProbeError, CheckpointError, FileNotFoundError, ValueError) as err:
        raise SystemExit(f"probe: {err}")
    log(text)
    if args.json:
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
    return report


def finetune_main(args, cfg, seeds):
    from .study import run_ablations, run_sweep

    if args.steps < 1 or args.warmup_steps < 0 or args.eval_every < 0:
        raise SystemExit("--steps must be positive, --warmup_steps and --eval_every not negative")
    try:
        args.encoder_lr = parse_rates(args.encoder_lr, args.lr)
        args.best_encoder_lr = parse_best_rates(args.best_encoder_lr)
    except ValueError as err:
        raise SystemExit(f"probe: {err}")
    try:
        if args.val_data:
            args.val_data = str(resolve_data(args, cfg, args.val_data))
        data_path = resolve_data(args, cfg)
        if args.variant or args.random:
            if args.compare or args.ckpt:
                raise SystemExit("--variant takes the checkpoints itself: use it with --random")
            variants = [(name, cfg_file, ckpt) for name, cfg_file, ckpt in args.variant or []]

            def variant_cfg(cfg_file):
                return load_cfg(argparse.Namespace(cfg_file=cfg_file, set_cfgs=args.set_cfgs))
            return run_ablations(cfg, data_path, variants, args, seeds, variant_cfg)
        if not args.compare:
            raise SystemExit("--finetune runs the sweep with --compare CKPT (pre-trained against random init)")
        return run_sweep(cfg, data_path, args.compare, args, seeds)
    except (ProbeError, CheckpointError, FileNotFoundError, ValueError) as err:
        raise SystemExit(f"probe: {err}")


def parse_rates(text, lr):
    """'2e-4,2e-3' -> [0.0002, 0.002]; None -> [lr / 10]."""
    if text is None:
        return [lr / 10]
    try:
        rates = [float(v) for v in str(text).split(",") if v.strip()]
    except ValueError:
        rates = []
    if not rates or min(rates) <= 0:
        raise ValueError(f"--encoder_lr {text!r}: positive numbers, comma-separated (e.g. 2e-4,6.7e-4,2e-3)")
    return list(dict.fromkeys(rates))


def parse_best_rates(text):
    """'pretrained=2e-4,random=2e-3[,random_steps=144]' -> {'pretrained': 0.0002, 'random': 0.002
    [, 'random_steps': 144]}; None -> None."""
    if text is None:
        return None
    out = {}
    for part in str(text).split(","):
        init, _, value = part.partition("=")
        try:
            out[init.strip()] = float(value)
        except ValueError:
            pass
    steps = out.pop("random_steps", None)
    if set(out) != {"pretrained", "random"} or min(out.values()) <= 0 or (steps is not None and (
            steps < 1 or steps != int(steps))):
        raise ValueError(f"--best_encoder_lr {text!r}: give pretrained=LR,random=LR (positive numbers), as a "
                         "validation --report prints it, and optionally random_steps=N (random init's own schedule)")
    if steps is not None:
        out["random_steps"] = int(steps)
    return out


def _jsonable(result):
    return {"ap": {name: {str(t): v for t, v in aps.items()} for name, aps in result["ap"].items()},
            "mean": {str(t): v for t, v in result["mean"].items()}, "probe_map": result["probe_map"],
            "loss_first_epoch": result["loss_first_epoch"], "loss_last_epoch": result["loss_last_epoch"]}


if __name__ == "__main__":
    sys.exit(main())
