"""Several datasets pre-training one encoder: one voxel geometry, one feature list, each source with its own reader
and augmentation.

    DATA_CONFIG:
        DATASET: CombinedDataset
        DATA_PATH: data                      # required by the loader; the sources have their own
        POINT_CLOUD_RANGE: [...]             # shared: every source is cropped and voxelized with it
        POINT_FEATURE_ENCODING: {encoding_type: absolute_coordinates_encoding, used_feature_list: [x, y, z]}
        DATA_PROCESSOR: [...]                # shared: crop, shuffle, voxelize, bev_mae_masking
        SOURCES:
            - _BASE_CONFIG_: cfgs/dataset_configs/waymo_dataset.yaml    # or the dataset keys written inline
              WEIGHT: 1.0
            - _BASE_CONFIG_: cfgs/dataset_configs/nuscenes_dataset.yaml
              WEIGHT: 2.0
              SHIFT_COOR: [0.0, 0.0, 1.8]     # optional, added to xyz right after reading
            - {DATASET: FolderDataset, DATA_PATH: /fleet/scans, COLUMNS: [x, y, z, intensity]}

Each source is built by its own reader class (DATASET of the source) with its own DATA_PATH, splits, sampling,
sweeps and DATA_AUGMENTOR; its POINT_CLOUD_RANGE, DATA_PROCESSOR and used_feature_list are replaced by the shared
ones, so its src_feature_list must contain every shared feature (x, y, z across datasets). A sample is read and
augmented by its source, reduced to the shared features, then processed by the shared DATA_PROCESSOR.

WEIGHT is how many times, on average, each frame of the source is drawn per training epoch: the source holds
WEIGHT * frames slots of the epoch (rounded half up), slot j being frame perm[j % frames] of a permutation drawn per
epoch and source from the run's seed (1: every frame once; 2: twice; 0.5: a different random half each epoch).
Evaluation mode reads every frame of every source once. Source `_BASE_CONFIG_` paths are tried relative to the
project root, then the working directory and its parents.
"""
import copy

import numpy as np
from easydict import EasyDict

from ..config import ConfigError, merge_new_config, project_root
from ..processor.sample_rng import STREAM_SOURCES
from ..schema import apply_columns, resolve
from .dataset import PretrainDataset
from .registry import READERS, resolve_data_path

SOURCE_KEY = "_combined_source"
SOURCE_ONLY_KEYS = ("WEIGHT", "SHIFT_COOR", "NAME")


def _source_name(cfg, index):
    return cfg.get("NAME") or f"{index}:{cfg.DATASET}"


class CombinedDataset(PretrainDataset):
    def __init__(self, dataset_cfg, class_names, training=True, root_path=None, logger=None):
        dataset_cfg = copy.deepcopy(dataset_cfg)
        encoding = dataset_cfg.POINT_FEATURE_ENCODING
        encoding.setdefault("src_feature_list", list(encoding.used_feature_list))
        if list(encoding.src_feature_list) != list(encoding.used_feature_list):
            raise ConfigError("DATA_CONFIG.POINT_FEATURE_ENCODING of a CombinedDataset: give only used_feature_list "
                              "(the features every source is reduced to); each source names its own "
                              "src_feature_list")
        augmentor = dataset_cfg.get("DATA_AUGMENTOR") or {}
        if augmentor.get("AUG_CONFIG_LIST"):
            raise ConfigError("DATA_CONFIG.DATA_AUGMENTOR of a CombinedDataset: augmentation belongs to each "
                              "source (SOURCES[i].DATA_AUGMENTOR); remove the top-level one")
        sources_cfg = dataset_cfg.get("SOURCES") or []
        if not sources_cfg:
            raise ConfigError("DATA_CONFIG.SOURCES of a CombinedDataset: list at least one source dataset config")
        super().__init__(dataset_cfg, class_names, training, root_path, logger)
        self.data_augmentor = None
        self._perm_cache = {}

        self.sources, self.names, self.weights, self.shifts = [], [], [], []
        for i, entry in enumerate(sources_cfg):
            cfg = self._source_cfg(entry, dataset_cfg, i)
            name = _source_name(cfg, i)
            weight = resolve("source", cfg, where=f"DATA_CONFIG.SOURCES[{i}]").WEIGHT
            shift = cfg.get("SHIFT_COOR")
            if cfg.DATASET not in READERS:
                raise ConfigError(f"DATA_CONFIG.SOURCES[{i}].DATASET = {cfg.DATASET!r}: use one of {sorted(READERS)}")
            for key in SOURCE_ONLY_KEYS:
                cfg.pop(key, None)
            source = READERS[cfg.DATASET](dataset_cfg=cfg, class_names=class_names, training=training,
                                           root_path=resolve_data_path(cfg.DATA_PATH, project_root()), logger=logger)
            self.sources.append(source)
            self.names.append(name)
            self.weights.append(float(weight))
            self.shifts.append(None if shift is None else np.asarray(shift, dtype=np.float32).reshape(3))
        self.slots = np.array([int(np.floor(w * len(s) + 0.5)) if training else len(s)
                               for w, s in zip(self.weights, self.sources)], dtype=np.int64)
        if self.slots.sum() == 0:
            raise ConfigError("DATA_CONFIG.SOURCES: every source has WEIGHT 0 (or no frames)")
        self.offsets = np.concatenate([[0], np.cumsum(self.slots)])
        if logger is not None:
            parts = ", ".join(f"{n} {len(s)} frames x {w:g} = {k}" for n, s, w, k in
                              zip(self.names, self.sources, self.weights, self.slots))
            logger.info(f"Combined dataset ({self.mode}): {parts}; {int(self.slots.sum())} samples per epoch, "
                        f"features {list(encoding.used_feature_list)}")

    @staticmethod
    def _source_cfg(entry, top, index):
        entry = EasyDict(copy.deepcopy(dict(entry)))
        cfg = merge_new_config(EasyDict(), entry, source_file=project_root() / "cfgs" / "combined" / "_source.yaml")
        if "DATASET" not in cfg or "DATA_PATH" not in cfg:
            raise ConfigError(f"DATA_CONFIG.SOURCES[{index}]: a dataset config with DATASET and DATA_PATH (or a "
                              "_BASE_CONFIG_ naming one)")
        shared = list(top.POINT_FEATURE_ENCODING.used_feature_list)
        if cfg.get("COLUMNS") is not None:  # a folder source's columns: every shared feature must be among them
            cfg.setdefault("POINT_FEATURE_ENCODING", EasyDict())
            cfg.POINT_FEATURE_ENCODING.used_feature_list = list(shared)
            apply_columns(cfg, where=f"DATA_CONFIG.SOURCES[{index}]")
            lacking = [f for f in shared if f not in cfg.COLUMNS]
            if lacking:
                raise ConfigError(f"DATA_CONFIG.SOURCES[{index}].COLUMNS {cfg.COLUMNS}: no {lacking} column, but "
                                  f"every source feeds the shared features {shared}")
        if "POINT_FEATURE_ENCODING" not in cfg:
            raise ConfigError(f"DATA_CONFIG.SOURCES[{index}] ({cfg.DATASET}): give its POINT_FEATURE_ENCODING "
                              "(src_feature_list: the columns its reader returns), or COLUMNS for a folder")
        cfg.POINT_CLOUD_RANGE = list(top.POINT_CLOUD_RANGE)
        cfg.DATA_PROCESSOR = copy.deepcopy(top.DATA_PROCESSOR)
        cfg.POINT_FEATURE_ENCODING.used_feature_list = shared
        cfg.POINT_FEATURE_ENCODING.encoding_type = top.POINT_FEATURE_ENCODING.encoding_type
        return cfg

    def __len__(self):
        return int(self.slots.sum())

    def locate(self, index, epoch=0):
        """(source, frame index within the source) of a sample index in the given epoch."""
        k = int(np.searchsorted(self.offsets, index, side="right") - 1)
        j = int(index - self.offsets[k])
        n = len(self.sources[k])
        if not self.training:
            return k, j
        cached = self._perm_cache.get(k)
        if cached is None or cached[0] != epoch:
            rng = np.random.default_rng([self.seed, epoch, STREAM_SOURCES, k])
            cached = self._perm_cache[k] = (epoch, rng.permutation(n))
        return k, int(cached[1][j % n])

    def get_sample(self, index, context=None):
        context = self.sample_context(index) if context is None else context
        k, frame = self.locate(index, context.epoch)
        sample = self.sources[k].get_sample(frame, context.for_source())
        sample[SOURCE_KEY] = k
        sample["metadata"] = dict(sample.get("metadata") or {}, source=self.names[k])
        return sample

    def prepare_data(self, data_dict):
        """The source's own steps (shift, augmentation, feature selection), then the shared pipeline."""
        k = data_dict.pop(SOURCE_KEY)
        source, shift = self.sources[k], self.shifts[k]
        if shift is not None:
            data_dict["points"][:, :3] += shift
        if self.training and source.data_augmentor is not None:
            data_dict = source.data_augmentor.forward(data_dict)
        data_dict = source.point_feature_encoder.forward(data_dict)
        return super().prepare_data(data_dict)
