"""The datasets a config's DATASET names (`__all__`, a plain dict as in OpenPCDet: the readers of registry.READERS
beside CombinedDataset, which combines them) and the pre-training DataLoader."""
from functools import partial

from torch.utils.data import DataLoader

from ..config import ConfigError
from .dataset import BadSampleError, PretrainDataset, collate_batch
from .combined import CombinedDataset
from .folder import FolderDataset
from .kitti import KittiDataset
from .nuscenes import NuScenesDataset
from .registry import READERS, resolve_data_path
from .sampler import EpochDistributedSampler, worker_init
from .waymo import WaymoDataset

__all__ = {**READERS, "CombinedDataset": CombinedDataset}


def build_dataset(dataset_cfg, class_names, training=True, logger=None, root_dir=None):
    name = dataset_cfg.DATASET
    if name not in __all__:
        raise ConfigError(f"DATA_CONFIG.DATASET = {name!r}: pcdet_bevmae reads {sorted(__all__)}")
    root = resolve_data_path(dataset_cfg.DATA_PATH, root_dir)
    return __all__[name](dataset_cfg=dataset_cfg, class_names=class_names, training=training, root_path=root,
                         logger=logger)


def build_dataloader(dataset_cfg, class_names, batch_size, dist=False, workers=4, training=True, seed=0,
                     logger=None, root_dir=None, rank=0, world_size=1, pin_memory=False, ignore_signals=()):
    """(dataset, loader, sampler); `ignore_signals`: signals the DataLoader workers ignore (tools/train.py's stop
    signals, which its main process handles)."""
    dataset = build_dataset(dataset_cfg, class_names, training=training, logger=logger, root_dir=root_dir)
    dataset.seed = seed
    sampler = EpochDistributedSampler(dataset, num_replicas=world_size, rank=rank, shuffle=training, seed=seed,
                                      drop_last=False)
    loader = DataLoader(
        dataset, batch_size=batch_size, sampler=sampler, num_workers=workers, pin_memory=pin_memory,
        collate_fn=collate_batch, drop_last=False, timeout=0,
        persistent_workers=workers > 0, prefetch_factor=2 if workers > 0 else None,
        worker_init_fn=partial(worker_init, seed=seed, ignore_signals=tuple(ignore_signals)),
    )
    return dataset, loader, sampler
