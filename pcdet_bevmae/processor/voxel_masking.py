"""Random voxel masking: the `voxel_mae_masking` DataProcessor step of the voxel-masking baseline.

Per sample, `MASK_RATIO` of the non-empty fine voxels are drawn uniformly (the count rule of BEV masking:
round half up, at least one voxel kept visible and one masked once there are two). Masked voxels leave the
encoder input: `voxels`, `voxel_coords` and `voxel_num_points` keep the visible voxels only, in their order.
The step writes:

| key | dtype, shape | content |
|---|---|---|
| voxel_mask_coords | int32 [M, 3] | (z, y, x) of the masked voxels, in their original voxel order |
| voxel_mask_points | float32 [N, 3] | every point of a masked voxel (all, not the per-voxel cap): offset to the voxel centre / voxel size (`normalized`, in [-0.5, 0.5]) or in metres (`absolute`) |
| voxel_mask_point_voxel | int32 [N] | row of `voxel_mask_coords` each target point belongs to |

A point belongs to the voxel floor((p - min) / v) in float32, as the voxelizer assigns it; points of voxels the
voxelizer dropped (MAX_NUMBER_OF_VOXELS) are in no voxel and are never targets. Work is O(points log voxels);
nothing grid-sized is built.
"""
from functools import partial

import numpy as np

from ..defaults import VOXEL_MASKING_DEFAULTS
from ..geometry import point_voxel_indices, voxel_keys, voxel_targets
from ..schema import resolve
from .bev_masking import num_cells_to_mask, require_voxels
from .sample_rng import STREAM_MASK, sample_rng

VOXEL_MASK_OUTPUT_KEYS = ("voxel_mask_coords", "voxel_mask_points", "voxel_mask_point_voxel")


def draw_voxel_mask(voxel_coords, points, rng, ratio, voxel_size, point_cloud_range,
                    coord_target=VOXEL_MASKING_DEFAULTS["COORD_TARGET"]):
    """The mask and targets of one sample. `voxel_coords` are (z, y, x) indices; `points` [P, >=3].
    Returns the targets (keys above) and `keep`, the bool [V] flag of the visible voxels."""
    voxel_coords = np.asarray(voxel_coords).astype(np.int64, copy=False).reshape(-1, 3)
    num_voxels = len(voxel_coords)
    n_mask = num_cells_to_mask(num_voxels, ratio)
    masked_rows = np.sort(rng.permutation(num_voxels)[:n_mask])
    keep = np.ones(num_voxels, dtype=bool)
    keep[masked_rows] = False
    masked = voxel_coords[masked_rows]

    idx, inside, grid = point_voxel_indices(points, voxel_size, point_cloud_range)
    masked_keys = voxel_keys(masked, grid)
    order = np.argsort(masked_keys, kind="stable")
    sorted_keys = masked_keys[order]
    point_keys = voxel_keys(idx[:, ::-1], grid)
    slot = np.searchsorted(sorted_keys, point_keys)
    slot_c = np.minimum(slot, max(n_mask - 1, 0))
    hit = inside & (n_mask > 0)
    if n_mask > 0:
        hit &= sorted_keys[slot_c] == point_keys
    point_row = order[slot_c[hit]] if n_mask > 0 else np.zeros(0, dtype=np.int64)

    offsets = voxel_targets(points[hit, :3], idx[hit][:, ::-1], voxel_size, point_cloud_range, coord_target)
    return {
        "keep": keep,
        "voxel_mask_coords": masked.astype(np.int32).reshape(-1, 3),
        "voxel_mask_points": offsets.astype(np.float32).reshape(-1, 3),
        "voxel_mask_point_voxel": point_row.astype(np.int32),
    }


def voxel_mae_masking(processor, data_dict=None, config=None):
    """DataProcessor step. Place it after `transform_points_to_voxels`; it removes the masked voxels."""
    if data_dict is None:
        return partial(voxel_mae_masking, processor, config=resolve("voxel_mae_masking", config))

    require_voxels(data_dict, "voxel_mae_masking")
    out = draw_voxel_mask(
        data_dict["voxel_coords"], data_dict["points"],
        rng=sample_rng(data_dict, STREAM_MASK),
        ratio=float(config["MASK_RATIO"]),
        voxel_size=processor.voxel_size,
        point_cloud_range=processor.point_cloud_range,
        coord_target=config["COORD_TARGET"],
    )
    keep = out.pop("keep")
    for key in ("voxels", "voxel_coords", "voxel_num_points"):
        data_dict[key] = data_dict[key][keep]
    data_dict.update(out)
    return data_dict
