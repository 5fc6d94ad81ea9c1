"""OpenPCDet's DataProcessor protocol, for the steps pre-training needs.

Each step is `step(data_dict=None, config=None)`: called with no data it returns a picklable partial, called
with a sample it mutates and returns it. Steps are looked up by name from `DATA_PROCESSOR[*].NAME`.
"""
from functools import partial

import numpy as np

from ..geometry import voxel_grid_size
from .bev_masking import bev_mae_masking
from .sample_rng import STREAM_SHUFFLE, sample_rng
from .voxel_masking import voxel_mae_masking


def mask_points_by_range(points, limit_range):
    """x and y inside the range, both ends included (z is left to the voxelizer), as OpenPCDet does."""
    return ((points[:, 0] >= limit_range[0]) & (points[:, 0] <= limit_range[3])
            & (points[:, 1] >= limit_range[1]) & (points[:, 1] <= limit_range[4]))


class VoxelGenerator:
    """spconv's CPU voxelizer (the one OpenPCDet uses), built lazily so the processor stays picklable."""

    def __init__(self, voxel_size, point_cloud_range, num_point_features, max_num_voxels, max_points_per_voxel):
        self.args = dict(vsize_xyz=list(voxel_size), coors_range_xyz=list(point_cloud_range),
                         num_point_features=int(num_point_features), max_num_voxels=int(max_num_voxels),
                         max_num_points_per_voxel=int(max_points_per_voxel))
        self._impl = None

    def __getstate__(self):
        return {"args": self.args, "_impl": None}

    def generate(self, points):
        from cumm import tensorview as tv
        from spconv.utils import Point2VoxelCPU3d

        if self._impl is None:
            self._impl = Point2VoxelCPU3d(**self.args)
        points = np.ascontiguousarray(points, dtype=np.float32)
        if points.shape[1] != self.args["num_point_features"]:
            raise ValueError(f"voxelizer expects {self.args['num_point_features']} point features, "
                             f"got {points.shape[1]}")
        voxels, coords, num_points = self._impl.point_to_voxel(tv.from_numpy(points))
        # The returned views alias the generator's buffers, which the next call overwrites.
        return voxels.numpy().copy(), coords.numpy().copy(), num_points.numpy().copy()


class DataProcessor:
    def __init__(self, processor_configs, point_cloud_range, training, num_point_features):
        self.point_cloud_range = np.asarray(point_cloud_range, dtype=np.float32)
        self.training = training
        self.num_point_features = num_point_features
        self.mode = "train" if training else "test"
        self.grid_size = self.voxel_size = None
        self.data_processor_queue = []
        for cur_cfg in processor_configs:
            if not hasattr(self, cur_cfg.NAME):
                raise ValueError(f"DATA_PROCESSOR step {cur_cfg.NAME!r} is unknown; known: "
                                 "mask_points_and_boxes_outside_range, shuffle_points, "
                                 "transform_points_to_voxels, bev_mae_masking, voxel_mae_masking")
            self.data_processor_queue.append(getattr(self, cur_cfg.NAME)(config=cur_cfg))

    def mask_points_and_boxes_outside_range(self, data_dict=None, config=None):
        if data_dict is None:
            return partial(self.mask_points_and_boxes_outside_range, config=config)
        points = data_dict["points"]
        data_dict["points"] = points[mask_points_by_range(points, self.point_cloud_range)]
        return data_dict

    def shuffle_points(self, data_dict=None, config=None):
        if data_dict is None:
            return partial(self.shuffle_points, config=config)
        if config.SHUFFLE_ENABLED[self.mode]:
            points = data_dict["points"]
            data_dict["points"] = points[sample_rng(data_dict, STREAM_SHUFFLE).permutation(len(points))]
        return data_dict

    def transform_points_to_voxels(self, data_dict=None, config=None):
        if data_dict is None:
            self.grid_size = voxel_grid_size(self.point_cloud_range, config.VOXEL_SIZE)
            self.voxel_size = config.VOXEL_SIZE
            self.voxel_generator = VoxelGenerator(
                config.VOXEL_SIZE, self.point_cloud_range, self.num_point_features,
                config.MAX_NUMBER_OF_VOXELS[self.mode], config.MAX_POINTS_PER_VOXEL)
            return partial(self.transform_points_to_voxels, config=config)

        voxels, coordinates, num_points = self.voxel_generator.generate(data_dict["points"])
        if not data_dict["use_lead_xyz"]:
            voxels = voxels[..., 3:]
        data_dict["voxels"] = voxels
        data_dict["voxel_coords"] = coordinates
        data_dict["voxel_num_points"] = num_points
        return data_dict

    def bev_mae_masking(self, data_dict=None, config=None):
        return bev_mae_masking(self, data_dict=data_dict, config=config)

    def voxel_mae_masking(self, data_dict=None, config=None):
        return voxel_mae_masking(self, data_dict=data_dict, config=config)

    def forward(self, data_dict):
        for cur_processor in self.data_processor_queue:
            data_dict = cur_processor(data_dict=data_dict)
        return data_dict
