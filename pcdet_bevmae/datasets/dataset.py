"""The label-free dataset template shared by every scan reader, and the collate of BEV-MAE batches."""
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch.utils.data as torch_data

from ..processor import DataProcessor
from ..processor.sample_rng import RNG_KEY, STREAM_REPLACE, SampleContext
from ..schema import resolve
from .augmentor import LabelFreeAugmentor
from .point_feature_encoder import PointFeatureEncoder

MAX_REPLACEMENTS = 20


class BadSampleError(Exception):
    """A scan that cannot be used (unreadable, wrong shape, no points in range)."""

    def __init__(self, path, reason):
        super().__init__(f"{path}: {reason}")
        self.path, self.reason = str(path), reason


def prepare_points(data_dict, augmentor, point_feature_encoder, data_processor):
    """The steps that make a read sample a training sample, in order: drop the points with a non-finite value
    (their count in `num_nonfinite_points`), augment (`augmentor` None: not), keep the used point features, and
    run the DataProcessor (crop, shuffle, voxelize, mask). The masking steps draw from the sample's RNG_KEY."""
    points = data_dict["points"]
    finite = np.isfinite(points).all(axis=1)
    data_dict["num_nonfinite_points"] = int(len(points) - finite.sum())
    if not finite.all():
        data_dict["points"] = points[finite]
    if augmentor is not None:
        data_dict = augmentor.forward(data_dict)
    data_dict = point_feature_encoder.forward(data_dict)
    return data_processor.forward(data_dict)


class PretrainDataset(torch_data.Dataset):
    """Subclasses implement `__len__` and `get_sample(index, context=None) -> {'points', 'frame_id', ...}`.

    Indices are plain ints or `(epoch, index)` pairs from `EpochDistributedSampler`. `__getitem__` hands
    `get_sample` the sample's `SampleContext` (seed, epoch, index): a reader draws its own randomness from
    `context.rng(stream)`, and the pipeline's streams (augmentation, shuffle, mask) are seeded by the same key, so
    a run's masks do not depend on the number of workers or ranks. Without a context (a direct call) a reader
    uses `self.sample_context(index)`, epoch 0. A bad scan is replaced by another one and reported in the batch
    as `bad_samples`.
    """

    def __init__(self, dataset_cfg, class_names, training=True, root_path=None, logger=None):
        self.dataset_cfg = dataset_cfg
        self.class_names = class_names
        self.training = training
        self.logger = logger
        self.root_path = Path(root_path if root_path is not None else dataset_cfg.DATA_PATH)
        self.mode = "train" if training else "test"
        self.data_settings = resolve("dataset", dataset_cfg)  # SEED, MAX_BAD_SAMPLE_FRACTION, DROP_REPEATED_SWEEPS
        self.seed = self.data_settings.SEED
        self.point_cloud_range = np.array(dataset_cfg.POINT_CLOUD_RANGE, dtype=np.float32)
        self.point_feature_encoder = PointFeatureEncoder(dataset_cfg.POINT_FEATURE_ENCODING)
        self.data_augmentor = LabelFreeAugmentor(dataset_cfg.get("DATA_AUGMENTOR")) if training else None
        self.data_processor = DataProcessor(dataset_cfg.DATA_PROCESSOR, point_cloud_range=self.point_cloud_range,
                                            training=training,
                                            num_point_features=self.point_feature_encoder.num_point_features)
        self.grid_size = self.data_processor.grid_size
        self.voxel_size = self.data_processor.voxel_size
        self.depth_downsample_factor = None

    def get_sample(self, index, context=None):
        raise NotImplementedError

    def sample_context(self, index, epoch=0):
        return SampleContext(self.seed, epoch, index)

    def __getitem__(self, key):
        epoch, index = key if isinstance(key, tuple) else (0, key)
        bad = []
        for attempt in range(MAX_REPLACEMENTS + 1):
            try:
                data_dict = self.read_prepared(index, epoch)
                break
            except BadSampleError as err:
                bad.append(str(err))
                index = int(self.sample_context(index, epoch).rng(STREAM_REPLACE, attempt).integers(len(self)))
        else:
            raise RuntimeError(f"{len(bad)} bad samples in a row, the last: {bad[-1]}; check the dataset")
        data_dict["bad_samples"] = bad
        return data_dict

    def read_prepared(self, index, epoch=0):
        """Sample `index` of `epoch` read and prepared, its random streams seeded by its SampleContext; raises
        BadSampleError for a scan that cannot be used."""
        context = self.sample_context(index, epoch)
        data_dict = self.get_sample(index, context)
        data_dict[RNG_KEY] = context.key
        return self.prepare_data(data_dict)

    def prepare_data(self, data_dict):
        augmentor = self.data_augmentor if self.training else None
        data_dict = prepare_points(data_dict, augmentor, self.point_feature_encoder, self.data_processor)
        if "voxel_coords" in data_dict and len(data_dict["voxel_coords"]) == 0:
            raise BadSampleError(data_dict.get("frame_id", "?"), "no points inside POINT_CLOUD_RANGE")
        data_dict.pop(RNG_KEY, None)
        return data_dict

    @staticmethod
    def collate_batch(batch_list, _unused=False):
        return collate_batch(batch_list)


_CONCAT = ("voxels", "voxel_num_points", "voxel_masked", "bev_mask_points", "bev_mask_density", "voxel_mask_points")
_WITH_BATCH_INDEX = ("points", "voxel_coords", "bev_mask_cells", "voxel_mask_coords")
# per-point row indices into a ragged per-sample table, offset by the rows of the samples before
_ROW_OF = {"bev_mask_point_cell": "bev_mask_cells", "voxel_mask_point_voxel": "voxel_mask_coords"}
_AS_LIST = ("bad_samples", "frame_id", "metadata")


def collate_batch(batch_list):
    """OpenPCDet's collate rules, plus the ragged BEV-MAE outputs (cell indices offset per sample)."""
    data = defaultdict(list)
    for sample in batch_list:
        for key, val in sample.items():
            data[key].append(val)
    batch_size = len(batch_list)
    ret = {}
    for key, vals in data.items():
        if key in _CONCAT:
            ret[key] = np.concatenate(vals, axis=0)
        elif key in _WITH_BATCH_INDEX:
            ret[key] = np.concatenate([np.pad(v, ((0, 0), (1, 0)), constant_values=i) for i, v in enumerate(vals)])
        elif key in _ROW_OF:
            offsets = np.cumsum([0] + [len(c) for c in data[_ROW_OF[key]]])
            ret[key] = np.concatenate([v.astype(np.int64) + offsets[i] for i, v in enumerate(vals)])
        elif key == "gt_boxes":
            width = max(v.shape[1] for v in vals)
            boxes = np.zeros((batch_size, max(len(v) for v in vals), width), dtype=np.float32)
            for i, v in enumerate(vals):
                boxes[i, :len(v), :v.shape[1]] = v
            ret[key] = boxes
        elif key == "bad_samples":
            ret[key] = [item for v in vals for item in v]
        elif key in _AS_LIST:
            ret[key] = list(vals)
        else:
            ret[key] = np.stack(vals, axis=0)
    ret["batch_size"] = batch_size
    return ret
