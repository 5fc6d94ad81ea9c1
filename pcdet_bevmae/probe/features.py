"""The frozen encoder, the probe's frames and labels, and the BEV features computed once per frame.

Frames are read by the project's own readers with the pre-training config's geometry and point features, but
with the masking step removed (the VFE never sees `voxel_masked`), augmentation off and point shuffling off.

- processed Waymo (`DATASET: WaymoDataset`, also the demo scenes): probe-training frames from the train split,
  held-out frames from the val split (DATA_SPLIT); labels from each info's `annos` (`name`, `gt_boxes_lidar`,
  `num_points_in_gt`).
- KITTI (`DATASET: KittiDataset`): the same, with labels from label_2 + calib in the LiDAR frame.
- nuScenes (`DATASET: NuScenesDataset`, OpenPCDet's info files): labels from each info's `gt_boxes` [N, 9] and
  `gt_names` (`num_lidar_pts` for the point filter). When both INFO_PATH lists hold frames, train and val come
  from them; when only one does (a single annotated scene), its frames are ordered by timestamp and the last
  `val_frames` (default a third) are held out, the earlier ones train the head.

Boxes with fewer than `min_points` lidar points are dropped from both training targets and evaluation (a lidar
probe cannot see them). When fewer frames are asked for than a split has, they are spread evenly over it.
"""
import copy
import hashlib
import json
import pickle
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from ..config import to_plain
from ..datasets.dataset import collate_batch
from ..datasets.io import file_sha256
from ..defaults import MAP_TO_BEV_DEFAULTS, MASKING_STEPS
from ..engine.trainer import load_data_to_device
from ..processor.sample_rng import seed_global_rngs
from ..schema import resolve
from ..transfer.encoder import BEV_ENCODER_PREFIXES, PretrainedLoadError
from ..transfer.load import load_pretrained
from .errors import ProbeError

MASKING_STEP_NAMES = tuple(MASKING_STEPS.values())


# ----------------------------------------------------------------------------- data

def probe_data_config(data_cfg, data_path=None, keep_masking=False):
    """A copy of DATA_CONFIG for probing: DATA_PATH replaced, masking steps removed (unless keep_masking), no
    augmentation, no shuffling."""
    data_cfg = copy.deepcopy(data_cfg)
    if data_path is not None:
        data_cfg.DATA_PATH = str(data_path)
    data_cfg.DATA_PROCESSOR = [step for step in data_cfg.get("DATA_PROCESSOR", [])
                               if keep_masking or step.get("NAME") not in MASKING_STEP_NAMES]
    for step in data_cfg.DATA_PROCESSOR:
        if step.get("NAME") == "shuffle_points":
            step.SHUFFLE_ENABLED = {"train": False, "test": False}
    if "DATA_AUGMENTOR" in data_cfg:
        data_cfg.DATA_AUGMENTOR.AUG_CONFIG_LIST = []
    return data_cfg


@dataclass
class FrameSet:
    dataset: object
    indices: list
    kind: str  # "waymo" | "nuscenes"

    def __len__(self):
        return len(self.indices)

    def info(self, k):
        return self.dataset.infos[self.indices[k]]

    def frame_id(self, k):
        info = self.info(k)
        return str(info.get("frame_id") or info.get("token") or Path(info.get("lidar_path", str(k))).stem)


def spread(available, wanted):
    """`wanted` indices of range(available), evenly spread (all of them when wanted is None or too many)."""
    if wanted is None or wanted >= available:
        return list(range(available))
    if wanted == 0:
        return []
    if wanted < 0:
        raise ProbeError(f"asked for {wanted} frames: at least 1")
    return sorted(set(np.round(np.linspace(0, available - 1, wanted)).astype(int).tolist()))


def waymo_split(data_cfg, mode):
    """The `mode` split of a processed-Waymo layout, read as a test split (no augmentation)."""
    from ..datasets.waymo import WaymoDataset

    cfg = copy.deepcopy(data_cfg)
    cfg.DATA_SPLIT = dict(cfg.DATA_SPLIT, test=cfg.DATA_SPLIT[mode])
    cfg.SAMPLED_INTERVAL = dict(cfg.SAMPLED_INTERVAL, test=cfg.SAMPLED_INTERVAL[mode])
    return WaymoDataset(cfg, class_names=None, training=False, root_path=cfg.DATA_PATH)


def kitti_split(data_cfg, mode):
    """The `mode` split of a KITTI layout with its labels (READ_LABELS), read as a test split."""
    from ..datasets.kitti import KittiDataset

    cfg = copy.deepcopy(data_cfg)
    cfg.DATA_SPLIT = dict(cfg.DATA_SPLIT, test=cfg.DATA_SPLIT[mode])
    info_path = cfg.get("INFO_PATH", {})
    cfg.INFO_PATH = dict(info_path, test=list(info_path.get(mode, [])))
    cfg.SAMPLED_INTERVAL = dict(cfg.get("SAMPLED_INTERVAL", {}), test=cfg.get("SAMPLED_INTERVAL", {}).get(mode, 1))
    cfg.READ_LABELS = True
    return KittiDataset(cfg, class_names=None, training=False, root_path=cfg.DATA_PATH)


SPLIT_READERS = {"WaymoDataset": waymo_split, "KittiDataset": kitti_split}  # infos with Waymo-style `annos`


def _nuscenes_dataset(data_cfg, files):
    from ..datasets.nuscenes import NuScenesDataset

    cfg = copy.deepcopy(data_cfg)
    cfg.INFO_PATH = dict(cfg.INFO_PATH, test=list(files))
    cfg.SAMPLED_INTERVAL = {"train": 1, "test": 1}
    return NuScenesDataset(cfg, class_names=None, training=False, root_path=cfg.DATA_PATH)


def _nonempty_info_files(data_cfg, mode):
    root = Path(data_cfg.DATA_PATH) / resolve("nuscenes", data_cfg).VERSION
    found = []
    for name in data_cfg.INFO_PATH.get(mode, []):
        path = root / name
        if path.is_file():
            with open(path, "rb") as f:
                if len(pickle.load(f)):
                    found.append(name)
    return found


def _all_frames(data_cfg, kind):
    """One dataset holding every frame of a DATA_PATH (train split, then val split)."""
    if kind in SPLIT_READERS:
        first, second = SPLIT_READERS[kind](data_cfg, "train"), SPLIT_READERS[kind](data_cfg, "test")
        seen = {info["frame_id"] for info in first.infos}
        first.infos = first.infos + [info for info in second.infos if info["frame_id"] not in seen]
        return first
    files = list(dict.fromkeys(_nonempty_info_files(data_cfg, "train") + _nonempty_info_files(data_cfg, "test")))
    if not files:
        raise ProbeError(f"no nuScenes info file with frames under {data_cfg.DATA_PATH}")
    return _nuscenes_dataset(data_cfg, files)


def open_frames(data_cfg, train_frames=None, val_frames=None, val_data_path=None):
    """(train FrameSet, val FrameSet) of a probe data config. With `val_data_path`, the held-out frames are all
    the frames (every split) of that DATA_PATH, read with the same config, and the head trains on the train split
    of DATA_PATH."""
    kind = data_cfg.get("DATASET")
    if val_data_path is not None:
        train, _ = open_frames(data_cfg, train_frames, 0)  # every frame of DATA_PATH may train
        other = copy.deepcopy(data_cfg)
        other.DATA_PATH = str(val_data_path)
        held = _all_frames(other, kind)
        return train, FrameSet(held, spread(len(held), val_frames), train.kind)
    if kind in SPLIT_READERS:
        train_set, val_set = SPLIT_READERS[kind](data_cfg, "train"), SPLIT_READERS[kind](data_cfg, "test")
        if not any("annos" in info for info in train_set.infos):
            raise ProbeError(f"{data_cfg.DATA_PATH}: the infos carry no 'annos' (boxes); the probe needs labelled "
                             "frames (tools/make_demo_data.py writes them unless --no_annos)")
        return (FrameSet(train_set, spread(len(train_set), train_frames), "waymo"),
                FrameSet(val_set, spread(len(val_set), val_frames), "waymo"))
    if kind == "NuScenesDataset":
        train_files = _nonempty_info_files(data_cfg, "train")
        val_files = _nonempty_info_files(data_cfg, "test")
        if train_files and val_files:
            train_set, val_set = _nuscenes_dataset(data_cfg, train_files), _nuscenes_dataset(data_cfg, val_files)
            train_idx, val_idx = spread(len(train_set), train_frames), spread(len(val_set), val_frames)
        else:
            files = list(dict.fromkeys(train_files + val_files))
            if not files:
                raise ProbeError(f"no nuScenes info file with frames under {data_cfg.DATA_PATH}/"
                                 f"{data_cfg.get('VERSION')} (INFO_PATH {to_plain(data_cfg.INFO_PATH)})")
            train_set = val_set = _nuscenes_dataset(data_cfg, files)
            order = sorted(range(len(train_set)), key=lambda i: train_set.infos[i].get("timestamp", i))
            n_val = val_frames if val_frames is not None else max(1, len(order) // 3)
            if n_val >= len(order):
                raise ProbeError(f"--val_frames {n_val}: only {len(order)} frames, some must train the head")
            held, rest = order[len(order) - n_val:], order[:len(order) - n_val]
            train_idx = [rest[i] for i in spread(len(rest), train_frames)]
            val_idx = held
        if "gt_boxes" not in train_set.infos[train_idx[0]]:
            raise ProbeError("the nuScenes infos carry no gt_boxes / gt_names; build them with boxes")
        return FrameSet(train_set, train_idx, "nuscenes"), FrameSet(val_set, val_idx, "nuscenes")
    raise ProbeError(f"DATA_CONFIG.DATASET = {kind!r}: the probe reads labelled WaymoDataset (processed Waymo, demo "
                     "scenes), KittiDataset (label_2 + calib) or NuScenesDataset infos")


def frame_boxes(frames, k, class_names, min_points=1):
    """(boxes [K, 7] x, y, z, l, w, h, heading, labels [K] index into class_names) of frame k."""
    info = frames.info(k)
    if frames.kind == "waymo":
        annos = info.get("annos")
        if annos is None:
            return np.zeros((0, 7)), np.zeros(0, dtype=np.int64)
        boxes, names = np.asarray(annos["gt_boxes_lidar"]), np.asarray(annos["name"])
        points = annos.get("num_points_in_gt")
    else:
        boxes, names = np.asarray(info["gt_boxes"]), np.asarray(info["gt_names"])
        points = info.get("num_lidar_pts")
    boxes = boxes.reshape(-1, boxes.shape[-1] if boxes.size else 7)[:, :7].astype(np.float64)
    lookup = {name: i for i, name in enumerate(class_names)}
    labels = np.array([lookup.get(str(n), -1) for n in names], dtype=np.int64)
    keep = labels >= 0
    if points is not None and min_points > 0:
        keep &= np.asarray(points).reshape(-1) >= min_points
    return boxes[keep], labels[keep]


# ----------------------------------------------------------------------------- encoder

def build_probe_model(cfg, dataset, seed=0):
    """The pre-training network of `cfg.MODEL` at random init drawn from `seed` (the encoder is built first, so
    its weights depend on the seed alone)."""
    from ..models import build_network

    seed_global_rngs(seed, libraries=("torch",))
    return build_network(cfg.MODEL, num_class=len(cfg.CLASS_NAMES), dataset=dataset)


def encoder_modules(model):
    """VFE, backbone_3d and HeightCompression of a BEVMAE (or VoxelMAE, which has no map-to-BEV: a stock
    HeightCompression is added) network."""
    from ..models.map_to_bev import HeightCompression

    to_bev = getattr(model, "map_to_bev_module", None)
    if to_bev is None:
        from easydict import EasyDict

        to_bev = HeightCompression(EasyDict(MAP_TO_BEV_DEFAULTS))
    return [model.vfe, model.backbone_3d, to_bev]


def load_probe_encoder(model, ckpt_path, logger=None):
    """Copy the encoder weights (vfe., backbone_3d., map_to_bev_module.) of a checkpoint into `model` through the
    encoder-only policy of `transfer.load_pretrained`. Returns the number of tensors loaded."""
    try:
        report = load_pretrained(model, ckpt_path, policy="encoder-only", prefixes=BEV_ENCODER_PREFIXES)
    except PretrainedLoadError as err:
        raise ProbeError(f"{err}\n(the encoder of --cfg_file)") from None
    if logger is not None:
        total = sum(n for _, n in report.per_prefix.values())
        logger(f"loaded {len(report.loaded)}/{total} encoder tensors from {ckpt_path}")
    return len(report.loaded)


def freeze(model):
    """Eval mode (BatchNorm uses its running statistics and does not update them) and no gradients."""
    model.eval()
    for param in model.parameters():
        param.requires_grad_(False)
    return model


def encoder_output(modules, batch, masked=False, frozen=False):
    """The batch dict after the encoder modules (VFE, backbone_3d, map-to-BEV); its `spatial_features` is the BEV
    map [B, C, H, W]. A masked batch (`voxel_masked`) is refused unless `masked`, a module in training mode when
    `frozen`."""
    if "voxel_masked" in batch and not masked:
        raise ProbeError("the probe's data pipeline produced 'voxel_masked': masking must be off when probing")
    for module in modules:
        if frozen and module.training:
            raise ProbeError(f"{type(module).__name__} is in training mode; freeze() the encoder first")
        batch = module(batch)
    return batch


@torch.no_grad()
def encode_frame(modules, sample, device="cpu"):
    """BEV map [C, H, W] (float32, CPU) of one prepared sample through the frozen encoder."""
    batch = load_data_to_device(collate_batch([sample]), device)
    return encoder_output(modules, batch, frozen=True)["spatial_features"][0].float().cpu()


def file_digest(path):
    return file_sha256(path)[:16]


def list_digest(items):
    """SHA-256 of a list of names (frame ids), order included."""
    return hashlib.sha256(json.dumps([str(v) for v in items]).encode()).hexdigest()


def config_digest(*parts):
    return hashlib.sha1(json.dumps([to_plain(p) for p in parts], sort_keys=True, default=str).encode()).hexdigest()[:16]


def data_key(frames):
    """The cache folder of a FrameSet's data: frame ids repeat across data paths (generated sets all start at
    000000), so features are kept per resolved DATA_PATH."""
    root = str(Path(frames.dataset.root_path).resolve())
    return Path(root).name + "-" + hashlib.sha256(root.encode()).hexdigest()[:12]


def extract_features(modules, frames, cache_dir=None, encoder_key=None, device="cpu"):
    """[N, C, H, W] float32 BEV maps of the frames, computed once: with `cache_dir`, read from / written to
    `cache_dir/<encoder_key>/<data key>/<frame_id>.npy` (written to a temp file, then renamed)."""
    folder = Path(cache_dir) / encoder_key / data_key(frames) if cache_dir is not None else None
    if folder is not None:
        folder.mkdir(parents=True, exist_ok=True)
    maps = []
    for k in range(len(frames)):
        path = folder / f"{frames.frame_id(k)}.npy" if folder is not None else None
        if path is not None and path.is_file():
            maps.append(torch.from_numpy(np.load(path)))
            continue
        bev = encode_frame(modules, frames.dataset[frames.indices[k]], device)
        if path is not None:
            tmp = path.with_name(path.stem + ".tmp.npy")
            np.save(tmp, bev.numpy())
            tmp.replace(path)
        maps.append(bev)
    return torch.stack(maps)
