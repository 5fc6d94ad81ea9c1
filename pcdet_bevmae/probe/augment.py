"""The fine-tuning probe's augmentation: the eight symmetries of a square BEV grid centred on the sensor.

Symmetry k (0..7) turns the scene by (k % 4) quarter turns counter-clockwise, (x, y) -> (-y, x) each, and then,
for k >= 4, mirrors it, x -> -x. On a voxel grid whose x and y ranges are [-R, R) with the same voxel size and
count n along both, each of them maps voxels onto voxels: a quarter turn moves voxel (ix, iy) to (n - 1 - iy, ix),
the mirror moves ix to n - 1 - ix. So a prepared batch is transformed exactly, without voxelizing again: its
voxel indices, the x / y of its points (in the voxels and in `points`) and its boxes (centre and heading; a
quarter turn adds pi / 2 to the heading, the mirror maps it to pi - heading) move together.
"""
import math

import numpy as np
import torch

from .errors import ProbeError
from .targets import build_targets

NUM_SYMMETRIES = 8


class GridSymmetries:
    """The symmetries of one dataset's voxel grid, and the per-step draw of a run."""

    def __init__(self, dataset):
        pcr = np.asarray(dataset.point_cloud_range, dtype=np.float64)
        size = np.asarray(dataset.voxel_size, dtype=np.float64)
        grid = [int(v) for v in dataset.grid_size]
        if not (np.isclose(pcr[0], -pcr[3]) and np.isclose(pcr[1], -pcr[4]) and np.isclose(pcr[0], pcr[1])
                and np.isclose(size[0], size[1]) and grid[0] == grid[1]):
            raise ProbeError(f"--augment needs a square grid centred on the sensor (POINT_CLOUD_RANGE x and y "
                             f"[-R, R), equal voxel sizes along x and y); this one has range {pcr.tolist()}, voxel "
                             f"size {size.tolist()}")
        self.n = grid[0]
        used = list(dataset.point_feature_encoder.used_feature_list)
        if used[:2] != ["x", "y"]:
            raise ProbeError(f"--augment: the point features must start with x, y (used_feature_list {used})")

    @staticmethod
    def draw(steps, seed):
        """One symmetry per step, drawn from `seed` alone (the same for every init)."""
        gen = torch.Generator().manual_seed(int(seed) * 7919 + 17)
        return torch.randint(NUM_SYMMETRIES, (steps,), generator=gen).tolist()

    def batch(self, batch, k):
        """A copy of a collated batch with symmetry k applied to its voxels and points."""
        out = dict(batch)
        coords = batch["voxel_coords"].clone()  # (batch, z, y, x)
        ix, iy = coords[:, 3].clone(), coords[:, 2].clone()
        for _ in range(k % 4):
            ix, iy = self.n - 1 - iy, ix
        if k >= 4:
            ix = self.n - 1 - ix
        coords[:, 3], coords[:, 2] = ix, iy
        out["voxel_coords"] = coords
        out["voxels"] = batch["voxels"].clone()
        out["voxels"][..., 0], out["voxels"][..., 1] = xy_of(batch["voxels"][..., 0], batch["voxels"][..., 1], k)
        if "points" in batch:  # (batch, x, y, ...)
            out["points"] = batch["points"].clone()
            out["points"][:, 1], out["points"][:, 2] = xy_of(batch["points"][:, 1], batch["points"][:, 2], k)
        return out

    @staticmethod
    def boxes(boxes, k):
        """[K, 7] boxes (x, y, z, l, w, h, heading) with symmetry k applied."""
        boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
        out = boxes.copy()
        out[:, 0], out[:, 1] = xy_of(boxes[:, 0], boxes[:, 1], k)
        heading = out[:, 6] + (k % 4) * math.pi / 2
        if k >= 4:
            heading = math.pi - heading
        out[:, 6] = np.arctan2(np.sin(heading), np.cos(heading))
        return out

    def targets(self, targets, k, grid, num_classes, min_radius):
        """The training targets of one frame's boxes after symmetry k."""
        return build_targets(grid, self.boxes(targets.boxes, k), targets.centers[:, 0], num_classes, min_radius)

    def turned(self, batch, frame_targets, k, grid, num_classes, min_radius):
        """(batch, its frames' targets) after symmetry k: one training step's input."""
        return self.batch(batch, k), [self.targets(t, k, grid, num_classes, min_radius) for t in frame_targets]


def xy_of(x, y, k):
    """(x, y) after symmetry k, of arrays or tensors; the pair may share memory with the inputs, so write it into
    a copy, not into the arrays `x` and `y` are views of."""
    for _ in range(k % 4):
        x, y = -y, x
    if k >= 4:
        x = -x
    return x, y
