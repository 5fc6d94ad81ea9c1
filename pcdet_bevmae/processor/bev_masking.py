"""BEV-guided masking: the `bev_mae_masking` DataProcessor step.

Fine voxels are grouped into BEV cells of `BEV_STRIDE` voxels per side (the encoder's BEV stride, so cells
line up with its BEV feature map). Per sample, a fixed ratio of the non-empty cells is masked. The step
writes, for that sample:

| key | dtype, shape | content |
|---|---|---|
| voxel_masked | bool [V] | the voxel lies in a masked cell |
| bev_mask_cells | int32 [M, 2] | (cell_y, cell_x) of the masked cells, ascending by cell_y * W + cell_x |
| bev_mask_points | float32 [N, 3] | target coordinates of every in-range point of a masked cell |
| bev_mask_point_cell | int32 [N] | row of `bev_mask_cells` each target point belongs to |
| bev_mask_density | float32 [M] | density target per masked cell |

All work is O(points + voxels) with one lookup table of BEV-grid size; nothing full-resolution is built.
"""
from fractions import Fraction
from functools import partial

import numpy as np

from ..defaults import MASKING_DEFAULTS
from ..geometry import BevCells, grouped_targets
from ..schema import resolve
from .sample_rng import STREAM_MASK, sample_rng

MASK_OUTPUT_KEYS = ("voxel_masked", "bev_mask_cells", "bev_mask_points", "bev_mask_point_cell", "bev_mask_density")


def num_cells_to_mask(num_nonempty, ratio):
    """round(ratio * n) (halves up), keeping one cell visible, and one masked once there are two."""
    if num_nonempty <= 1:
        return 0
    # Exact decimal arithmetic: in binary floating point 0.7 * 45 is 31.4999..., which would round down.
    n = int(Fraction(str(ratio)) * num_nonempty + Fraction(1, 2))
    return int(min(max(n, 1), num_nonempty - 1))


def draw_bev_mask(voxel_coords, voxel_num_points, points, rng, ratio, stride, voxel_size, point_cloud_range,
                  coord_target=MASKING_DEFAULTS["COORD_TARGET"], density_target=MASKING_DEFAULTS["DENSITY_TARGET"]):
    """The mask and targets of one sample. `voxel_coords` are (z, y, x) indices; `points` [P, >=3]."""
    cells = BevCells.of(point_cloud_range, voxel_size, stride)
    voxel_coords = np.asarray(voxel_coords).astype(np.int64, copy=False)
    voxel_cell = cells.flat_cell_of_voxels(voxel_coords[:, 1], voxel_coords[:, 2])
    num_cells = cells.height * cells.width

    nonempty = np.zeros(num_cells, dtype=bool)
    nonempty[voxel_cell] = True
    nonempty_cells = np.flatnonzero(nonempty)
    n_mask = num_cells_to_mask(len(nonempty_cells), ratio)
    masked_cells = np.sort(nonempty_cells[rng.permutation(len(nonempty_cells))[:n_mask]])

    cell_row = np.full(num_cells, -1, dtype=np.int64)
    cell_row[masked_cells] = np.arange(n_mask)
    voxel_row = cell_row[voxel_cell]
    voxel_masked = voxel_row >= 0

    cell_y, cell_x = cells.cell_yx(masked_cells)
    xyz = np.ascontiguousarray(points[:, :3], dtype=np.float32)
    point_cell = cells.point_cells(xyz)
    point_row = np.where(point_cell >= 0, cell_row[point_cell], -1)
    offsets, gt_row = grouped_targets(xyz, point_row, cells.centres(cell_y, cell_x), cells.target_scale(coord_target))

    num_points = np.bincount(gt_row, minlength=n_mask).astype(np.float32)
    if density_target == "occupied_volume":
        occupied = np.bincount(voxel_row[voxel_masked], minlength=n_mask).astype(np.float32)
        density = num_points / np.maximum(occupied, 1)
    elif density_target == "official":
        capped = np.bincount(voxel_row[voxel_masked], weights=voxel_num_points[voxel_masked], minlength=n_mask)
        density = (capped / float(stride * stride)).astype(np.float32)
    else:  # num_points (the schema checks the name)
        density = num_points

    return {
        "voxel_masked": voxel_masked,
        "bev_mask_cells": np.stack([cell_y, cell_x], axis=1).astype(np.int32),
        "bev_mask_points": offsets,
        "bev_mask_point_cell": gt_row.astype(np.int32),
        "bev_mask_density": density.astype(np.float32),
    }


def require_voxels(data_dict, step_name):
    """Masking steps read one voxelization of the sample: fail clearly when it is missing or doubled."""
    if "voxel_coords" not in data_dict:
        raise KeyError(f"{step_name} needs voxels: list it after transform_points_to_voxels in DATA_PROCESSOR")
    if isinstance(data_dict["voxel_coords"], list):
        raise ValueError(f"{step_name} does not support DOUBLE_FLIP voxelization; set DOUBLE_FLIP: False")


def bev_mae_masking(processor, data_dict=None, config=None):
    """DataProcessor step. Place it after `transform_points_to_voxels`; it never changes grid geometry."""
    if data_dict is None:
        return partial(bev_mae_masking, processor, config=resolve("bev_mae_masking", config))

    require_voxels(data_dict, "bev_mae_masking")
    data_dict.update(draw_bev_mask(
        data_dict["voxel_coords"], data_dict["voxel_num_points"], data_dict["points"],
        rng=sample_rng(data_dict, STREAM_MASK),
        ratio=float(config["MASK_RATIO"]),
        stride=int(config["BEV_STRIDE"]),
        voxel_size=processor.voxel_size,
        point_cloud_range=processor.point_cloud_range,
        coord_target=config["COORD_TARGET"],
        density_target=config["DENSITY_TARGET"],
    ))
    return data_dict
