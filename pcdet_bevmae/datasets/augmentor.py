"""Label-free world augmentation: flip, rotation, scaling of the whole scan (boxes follow if present)."""
import numpy as np

from ..config import ConfigError
from ..processor.sample_rng import STREAM_AUGMENT, sample_rng

SUPPORTED = ("random_world_flip", "random_world_rotation", "random_world_scaling")


class LabelFreeAugmentor:
    def __init__(self, augmentor_configs):
        augmentor_configs = augmentor_configs or {}
        disabled = set(augmentor_configs.get("DISABLE_AUG_LIST", []))
        self.queue = []
        for aug in augmentor_configs.get("AUG_CONFIG_LIST", []):
            if aug.NAME in disabled:
                continue
            if aug.NAME == "gt_sampling":
                raise ConfigError("DATA_CONFIG.DATA_AUGMENTOR: gt_sampling pastes labelled objects and has no place "
                                  "in label-free pre-training; add 'gt_sampling' to DISABLE_AUG_LIST or remove it")
            if aug.NAME not in SUPPORTED:
                raise ConfigError(f"DATA_CONFIG.DATA_AUGMENTOR: {aug.NAME!r} is not supported for pre-training; "
                                  f"use {list(SUPPORTED)} or add it to DISABLE_AUG_LIST")
            self.queue.append(aug)

    def forward(self, data_dict):
        rng = sample_rng(data_dict, STREAM_AUGMENT)
        for aug in self.queue:
            getattr(self, aug.NAME)(data_dict, aug, rng)
        return data_dict

    @staticmethod
    def random_world_flip(data_dict, config, rng):
        points, boxes = data_dict["points"], data_dict.get("gt_boxes")
        for axis in config.ALONG_AXIS_LIST:
            if axis not in ("x", "y"):
                raise ConfigError(f"random_world_flip.ALONG_AXIS_LIST: {axis!r} is not x or y")
            data_dict[f"flip_{axis}"] = do_flip = bool(rng.random() < 0.5)
            if not do_flip:
                continue
            flipped = 1 if axis == "x" else 0  # flipping along x negates y, and the reverse
            points[:, flipped] = -points[:, flipped]
            if boxes is not None and len(boxes):
                boxes[:, flipped] = -boxes[:, flipped]
                boxes[:, 6] = -boxes[:, 6] if axis == "x" else -(boxes[:, 6] + np.pi)

    @staticmethod
    def random_world_rotation(data_dict, config, rng):
        lo, hi = config.WORLD_ROT_ANGLE if isinstance(config.WORLD_ROT_ANGLE, (list, tuple)) \
            else (-config.WORLD_ROT_ANGLE, config.WORLD_ROT_ANGLE)
        angle = rng.uniform(lo, hi)
        cos, sin = np.cos(angle), np.sin(angle)
        rot = np.array([[cos, sin], [-sin, cos]], dtype=np.float32)  # row vectors: p @ rot rotates by +angle
        points = data_dict["points"]
        points[:, :2] = points[:, :2] @ rot
        boxes = data_dict.get("gt_boxes")
        if boxes is not None and len(boxes):
            boxes[:, :2] = boxes[:, :2] @ rot
            boxes[:, 6] += angle
        data_dict["noise_rot"] = float(angle)

    @staticmethod
    def random_world_scaling(data_dict, config, rng):
        lo, hi = config.WORLD_SCALE_RANGE
        scale = rng.uniform(lo, hi)
        data_dict["points"][:, :3] *= scale
        boxes = data_dict.get("gt_boxes")
        if boxes is not None and len(boxes):
            boxes[:, :6] *= scale
        data_dict["noise_scale"] = float(scale)
