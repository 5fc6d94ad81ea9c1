"""`tools/train.py`: BEV-MAE pre-training with OpenPCDet's command-line flags.

`main` runs four steps: the config (a detector config is handed to OpenPCDet), the run's set-up (ranks, output
folders, logger, device), the build (loader, model, optimizer, GradScaler), then the resume and the schedules.
A stop signal ends the run with a checkpoint and exit code 75, "restart me" (preemption.py, docs/preemption.md).
"""
import argparse
import datetime
import logging
import os
import shutil
import sys
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from ..backends.dist import gather_objects, init_distributed, is_distributed, max_parameter_spread
from ..checkpoints.files import find_resume_checkpoint, load_checkpoint, load_model_state
from ..config import ConfigError, cfgs_folder, log_config_to_file, project_root
from ..defaults import MASKING_STEPS
from ..models.amp import keep_input_layer_fp32, training_amp
from ..models.sync_bn import convert_sync_batchnorm
from ..processor.sample_rng import seed_global_rngs
from ..schema import load_config, resolve, validate_config
from ..transfer.load import load_pretrained
from ..version import add_version_flag
from .midepoch import Position
from .optimization import build_optimizer, build_scheduler
from .preemption import RESTART_EXIT_CODE, Keeper, Preempted, StopSignals, add_flags, parse_signals
from .trainer import TrainingError, train_model


def build_parser():
    parser = argparse.ArgumentParser(description="BEV-MAE pre-training")
    parser.add_argument("--cfg_file", type=str, required=True, help="pre-training config (yaml)")
    parser.add_argument("--batch_size", type=int, default=None, help="total batch size over all ranks")
    parser.add_argument("--epochs", type=int, default=None)
    parser.add_argument("--workers", type=int, default=min(4, os.cpu_count() or 1),
                        help="DataLoader workers per rank (default: 4, at most the CPU count)")
    parser.add_argument("--extra_tag", type=str, default="default")
    parser.add_argument("--ckpt", type=str, default=None, help="resume from this checkpoint")
    parser.add_argument("--pretrained_model", type=str, default=None, help="initialise weights from a checkpoint")
    parser.add_argument("--launcher", choices=["none", "pytorch", "slurm"], default="none")
    parser.add_argument("--tcp_port", type=int, default=18888)
    parser.add_argument("--dist_timeout", type=int, default=1800,
                        help="seconds a collective may wait before the run fails (a dead rank ends the others)")
    parser.add_argument("--sync_bn", action="store_true", default=False)
    parser.add_argument("--fix_random_seed", action="store_true", default=False)
    parser.add_argument("--seed", type=int, default=666, help="base seed of masks and augmentation")
    parser.add_argument("--ckpt_save_interval", type=int, default=1)
    parser.add_argument("--local_rank", "--local-rank", dest="local_rank", type=int, default=None)
    parser.add_argument("--max_ckpt_save_num", type=int, default=30)
    parser.add_argument("--use_amp", action="store_true", default=False,
                        help="mixed precision: fp16 autocast + GradScaler on CUDA, bf16 autocast on a CPU with "
                             "AVX512 / AMX and fp32 on one without (OPTIMIZATION.AMP_DTYPE float16 / bfloat16 "
                             "to choose)")
    parser.add_argument("--output_dir", type=str, default=None, help="default: <project root>/output/<group>/<cfg>/<extra_tag>, the project root "
                        "being the folder that holds the config's cfgs/ tree (else the working directory)")
    parser.add_argument("--no_progress", action="store_true", help="no tqdm bar (log lines only)")
    add_flags(parser)
    parser.add_argument("--set", dest="set_cfgs", default=None, nargs=argparse.REMAINDER,
                        help="override config keys: --set A.B 1 C.D '[1, 2]' (must come last)")
    return add_version_flag(parser)


def cfg_group_and_tag(cfg_file):
    """`cfgs/waymo/x.yaml` → ('waymo', 'x'); the group is the path below the last `cfgs` folder."""
    path = Path(cfg_file)
    folder = cfgs_folder(path)
    group = path.resolve().parent.relative_to(folder) if folder is not None else Path(path.parent.name)
    return group, path.stem


def create_logger(log_file, rank):
    logger = logging.getLogger("pcdet_bevmae")
    logger.handlers.clear()
    logger.propagate = False
    logger.setLevel(logging.INFO if rank == 0 else logging.ERROR)
    formatter = logging.Formatter("%(asctime)s  %(levelname)5s  %(message)s")
    console = logging.StreamHandler(sys.stdout)
    console.setFormatter(formatter)
    logger.addHandler(console)
    if log_file is not None:
        file_handler = logging.FileHandler(log_file)
        file_handler.setFormatter(formatter)
        logger.addHandler(file_handler)
    return logger


def set_random_seed(seed):
    seed_global_rngs(seed)
    torch.backends.cudnn.deterministic = True
    torch.backends.cudnn.benchmark = False


def load_training_config(parser, argv):
    """(args, cfg) of a pre-training command line, the data checked against the config before anything is
    written. A detector config goes to OpenPCDet's training instead (SystemExit with its exit code)."""
    # Detector configs go to OpenPCDet's tools/train.py, which has flags of its own: parse leniently first.
    args, unknown = parser.parse_known_args(argv)
    try:
        cfg = load_config(args.cfg_file, args.set_cfgs, validate=False)
        if cfg.MODEL.NAME not in MASKING_STEPS:
            from ..openpcdet.train import hand_detector_config_to_openpcdet
            hand_detector_config_to_openpcdet(cfg, args.cfg_file, argv)
        if unknown:
            parser.error(f"unrecognized arguments: {' '.join(unknown)}")
        validate_config(cfg)
        from ..datasets.preflight import check_data
        check_data(cfg.DATA_CONFIG, root_dir=project_root(args.cfg_file), class_names=cfg.CLASS_NAMES)
    except ConfigError as err:
        raise SystemExit(f"config error in {args.cfg_file}: {err}")
    try:
        args.stop_signals = parse_signals(args.stop_signals)
    except ValueError as err:
        parser.error(str(err))
    if args.ckpt_save_iters < 0 or args.ckpt_save_minutes < 0 or args.max_ckpt_save_num < 1:
        parser.error("--ckpt_save_iters and --ckpt_save_minutes must be >= 0, --max_ckpt_save_num >= 1")
    return args, cfg


@dataclass
class Run:
    """Where and how this process trains."""
    cfg: Any
    world_size: int
    rank: int
    batch_per_rank: int
    epochs: int
    output_dir: Path
    ckpt_dir: Path
    logger: logging.Logger
    device: torch.device
    amp_dtype: Any
    use_scaler: bool
    tb_log: Any


def set_up(args, cfg):
    """Join the ranks, then the output folders, the logger (with the arguments and the config), the device."""
    world_size, rank, _ = init_distributed(args.launcher, args.tcp_port, args.local_rank,
                                           timeout_s=args.dist_timeout)
    optim_cfg = cfg.OPTIMIZATION
    if args.batch_size is None:
        batch_per_rank = optim_cfg.BATCH_SIZE_PER_GPU
    else:
        if args.batch_size % world_size:
            raise SystemExit(f"--batch_size {args.batch_size} is the total over {world_size} ranks and must be "
                             f"divisible by it; use a multiple of {world_size}")
        batch_per_rank = args.batch_size // world_size
    epochs = args.epochs if args.epochs is not None else optim_cfg.NUM_EPOCHS
    if args.fix_random_seed:
        set_random_seed(args.seed + rank)

    group, tag = cfg_group_and_tag(args.cfg_file)
    # As OpenPCDet: under the project root's output/ (the folder holding the config's cfgs/ tree), from any cwd.
    default_dir = project_root(args.cfg_file) / "output" / group / tag / args.extra_tag
    output_dir = Path(args.output_dir) if args.output_dir else default_dir
    ckpt_dir = output_dir / "ckpt"
    if rank == 0:
        ckpt_dir.mkdir(parents=True, exist_ok=True)
    log_file = output_dir / f"train_{datetime.datetime.now():%Y%m%d-%H%M%S}.log" if rank == 0 else None
    logger = create_logger(log_file, rank)
    logger.info("**********************Start logging**********************")
    backend = f" ({torch.distributed.get_backend()})" if is_distributed() else ""
    logger.info(f"world size {world_size}{backend}, batch size per rank {batch_per_rank}, epochs {epochs}")
    for key, val in vars(args).items():
        logger.info(f"{key:20s} {val}")
    log_config_to_file(cfg, logger=logger)
    if rank == 0:
        shutil.copy(args.cfg_file, output_dir)

    device = torch.device(f"cuda:{torch.cuda.current_device()}" if torch.cuda.is_available() else "cpu")
    use_amp = args.use_amp or optim_cfg.USE_AMP
    amp_dtype, use_scaler, amp_note = training_amp(device.type, optim_cfg.AMP_DTYPE) if use_amp else (None, False, None)
    if amp_note:
        (logger.info if amp_dtype is None else logger.warning)(amp_note)
    tb_log = None
    if rank == 0:
        from tensorboardX import SummaryWriter
        tb_log = SummaryWriter(log_dir=str(output_dir / "tensorboard"))
    return Run(cfg, world_size, rank, batch_per_rank, epochs, output_dir, ckpt_dir, logger, device, amp_dtype,
               use_scaler, tb_log)


def build(args, run):
    """(dataset, loader, sampler, model, optimizer, GradScaler or None) of the run, the model on its device."""
    from ..datasets import build_dataloader
    from ..models import build_network

    cfg, device, logger = run.cfg, run.device, run.logger
    dataset, loader, sampler = build_dataloader(
        cfg.DATA_CONFIG, cfg.CLASS_NAMES, batch_size=run.batch_per_rank, workers=args.workers, training=True,
        seed=args.seed, logger=logger, root_dir=project_root(args.cfg_file), rank=run.rank,
        world_size=run.world_size, pin_memory=device.type == "cuda", ignore_signals=args.stop_signals)
    model = build_network(cfg.MODEL, num_class=len(cfg.CLASS_NAMES), dataset=dataset)
    if args.sync_bn and run.world_size > 1:
        model = convert_sync_batchnorm(model, device)
    model.to(device)
    if run.amp_dtype is not None:
        keep_input_layer_fp32(model.backbone_3d)
        logger.info(f"AMP on {device.type}: {str(run.amp_dtype).replace('torch.', '')} autocast"
                    f"{' with a GradScaler' if run.use_scaler else ''}; the encoder's first layer (point features) "
                    "and the losses in fp32")
    optimizer = build_optimizer(model, cfg.OPTIMIZATION)
    scaler = (torch.amp.GradScaler(device.type, init_scale=cfg.OPTIMIZATION.LOSS_SCALE_FP16)
              if run.use_scaler else None)
    return dataset, loader, sampler, model, optimizer, scaler


def resume(args, run, model, optimizer, scaler=None):
    """(start epoch, start iteration, mid-epoch position or None): the pre-trained weights, then the checkpoint of
    --ckpt or the one of the run's ckpt/ folder furthest on that loads, if any (weights, optimizer and, with fp16
    AMP, GradScaler state; a mid-epoch checkpoint's place in its epoch, midepoch.Position)."""
    if args.pretrained_model:
        load_pretrained(model, args.pretrained_model, policy="report", prefixes=None, logger=run.logger)
    if args.ckpt:
        path, state = args.ckpt, load_checkpoint(args.ckpt)
    else:
        path, state = find_resume_checkpoint(run.ckpt_dir, logger=run.logger)
    if state is None:
        return 0, 0, None
    load_model_state(model, state["model_state"], strict=True, logger=run.logger)
    if state.get("optimizer_state") is not None:
        optimizer.load_state_dict(state["optimizer_state"])
    if scaler is not None and state.get("scaler_state") is not None:
        scaler.load_state_dict(state["scaler_state"])
    elif scaler is not None:
        run.logger.warning(f"{path} holds no GradScaler state: the loss scale starts again from "
                           "OPTIMIZATION.LOSS_SCALE_FP16")
    start_epoch, start_iter = int(state.get("epoch", 0)), int(state.get("it", 0))
    position = Position.of(state)
    inside = f", {position.state['epoch_iter']} iterations into epoch {start_epoch + 1}" if position else ""
    run.logger.info(f"resumed from {path} (epoch {start_epoch}, iteration {start_iter}{inside})")
    return start_epoch, start_iter, position


def wrap_distributed(model, device):
    if is_distributed():   # as in OpenPCDet: any launcher wraps the model, one process included
        ids = [device.index] if device.type == "cuda" else None
        return torch.nn.parallel.DistributedDataParallel(model, device_ids=ids)
    return model


def train(args, run, model, optimizer, loader, sampler, scaler, start_epoch, start_iter, position=None,
          signals=None):
    """The schedules from the start epoch on, the training, and its summary. Returns the per-epoch mean losses.
    A stop signal (`signals`, preemption.StopSignals) ends it with a checkpoint and SystemExit(75)."""
    cfg, logger, optim_cfg = run.cfg, run.logger, run.cfg.OPTIMIZATION
    scheduler, warmup = build_scheduler(optimizer, total_iters_each_epoch=len(loader), total_epochs=run.epochs,
                                        last_epoch=start_epoch - 1, optim_cfg=optim_cfg)
    picture = None
    if run.rank == 0 and optim_cfg.BEV_PICTURE_INTERVAL > 0:
        from ..viz.training_picture import TrainingPicture
        picture = TrainingPicture(cfg, optim_cfg.BEV_PICTURE_INTERVAL, logger)

    group, tag = cfg_group_and_tag(args.cfg_file)
    logger.info(f"**********************Start training {group}/{tag}({args.extra_tag})**********************")
    try:
        epoch_means, first_loss, stats = train_model(
            model, optimizer, loader, sampler, scheduler, optim_cfg, run.device, start_epoch, run.epochs, start_iter,
            run.rank, run.tb_log, run.ckpt_dir, logger, ckpt_save_interval=args.ckpt_save_interval,
            max_ckpt_save_num=args.max_ckpt_save_num, scaler=scaler,
            max_bad_fraction=resolve("dataset", cfg.DATA_CONFIG).MAX_BAD_SAMPLE_FRACTION,
            show_bar=not args.no_progress,
            warmup=warmup, amp_dtype=run.amp_dtype, picture=picture, cfg=cfg, position=position,
            keeper=Keeper(signals, args.ckpt_save_iters, 60 * args.ckpt_save_minutes, args.max_ckpt_save_num))
    except (TrainingError, Preempted) as err:   # raised on every rank together; said once
        stopped = isinstance(err, Preempted)
        if stopped and signals is not None:
            signals.ignore()
        if run.rank == 0:
            (logger.warning if stopped else logger.error)(
                f"{err}; exit {RESTART_EXIT_CODE}: run the same command again to resume" if stopped
                else f"training stopped: {err}")
            if run.tb_log is not None:
                run.tb_log.close()
        if is_distributed():
            torch.distributed.destroy_process_group()
        raise SystemExit(RESTART_EXIT_CODE if stopped else 1)
    finish(run, model, epoch_means, first_loss, stats)
    return epoch_means


def finish(run, model, epoch_means, first_loss, stats):
    logger = run.logger
    if run.rank == 0:
        if epoch_means:
            first, last = epoch_means[0], epoch_means[-1]
            logger.info(f"loss at start {first_loss:.4f}; mean loss of the first epoch {first:.4f}, of the last "
                        f"{last:.4f} ({100 * (last - first) / first:+.1f}%)")
        final = run.ckpt_dir / f"checkpoint_epoch_{run.epochs}.pth"
        logger.info(f"**********************End training; checkpoint: {final}**********************")
        if run.tb_log is not None:
            run.tb_log.close()
    if stats["skipped"]:
        logger.info(f"iterations skipped for a non-finite loss: {stats['skipped']}")
    if is_distributed():
        spread = max_parameter_spread(model)
        steps = gather_objects(stats["steps"])
        logger.info(f"largest parameter difference between the {run.world_size} ranks: {spread:.3g}; optimizer "
                    f"steps per rank: {steps}")
        torch.distributed.barrier()
        torch.distributed.destroy_process_group()


def main(argv=None):
    argv = list(sys.argv[1:] if argv is None else argv)
    args, cfg = load_training_config(build_parser(), argv)
    run = set_up(args, cfg)
    _, loader, sampler, model, optimizer, scaler = build(args, run)
    start_epoch, start_iter, position = resume(args, run, model, optimizer, scaler)
    model = wrap_distributed(model, run.device)
    # From here on a stop signal is noted and acted on after the iteration; before, it ends the process as it
    # always did (nothing to save yet, and a rank stuck joining the others still dies on a launcher's SIGTERM).
    signals = StopSignals(args.stop_signals).install()
    epoch_means = train(args, run, model, optimizer, loader, sampler, scaler, start_epoch, start_iter, position,
                        signals)
    signals.uninstall()
    return epoch_means


if __name__ == "__main__":
    warnings.filterwarnings("ignore", category=UserWarning, module="spconv")
    main()
