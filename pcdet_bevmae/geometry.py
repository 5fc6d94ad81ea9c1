"""The grid geometry every part shares: the voxel grid of a point-cloud range, the BEV cells of the encoder
stride, and the target coordinates of masked points and their inverse.

- A point lies in the voxel floor((p - min) / v), computed in float32 as spconv's voxelizer assigns points.
- The voxel grid has round((max - min) / v) voxels per axis (OpenPCDet's DataProcessor rule).
- A BEV cell is `stride` x `stride` voxels (the encoder's BEV stride, 8 for the stock encoders); the cell grid
  is ceil(grid / stride) per side, the size of the encoder's BEV map (three stride-2 padded convs). The probe's
  cells are float64 and sized from the map the encoder gave; a position's float cell coordinates are
  (x - x_min) / cell_x in float64 either way.
- Targets are offsets of a point to the centre of its cell (or fine voxel, for VoxelMAE), divided by a per-axis
  scale (`COORD_TARGETS` in defaults.py): the cell size and the range's height (`normalized`; VoxelMAE: the voxel
  size), the cell's (voxel's) x size on all three axes (`isotropic`), or 1 (`absolute`, metres). A cell's centre
  height is the middle of the range.
"""
from dataclasses import dataclass

import numba
import numpy as np

GRID_STEPS = ("transform_points_to_voxels", "transform_points_to_voxels_placeholder", "calculate_grid_size")


class GeometryError(ValueError):
    """A data config that gives no voxel grid; the message says what is missing."""


def voxel_grid_size(point_cloud_range, voxel_size):
    """int64 [3] voxels per axis (x, y, z)."""
    pcr = np.asarray(point_cloud_range, dtype=np.float32)
    vsize = np.asarray(voxel_size, dtype=np.float32)
    return np.round((pcr[3:6] - pcr[0:3]) / vsize).astype(np.int64)


def voxel_size_of(data_cfg):
    """VOXEL_SIZE of a DATA_CONFIG: the last grid step of DATA_PROCESSOR wins, as in OpenPCDet."""
    voxel_size = None
    for step in data_cfg.get("DATA_PROCESSOR", []) or []:
        if step.get("NAME") in GRID_STEPS:
            voxel_size = step.VOXEL_SIZE
    if voxel_size is None:
        raise GeometryError("DATA_CONFIG.DATA_PROCESSOR has no transform_points_to_voxels step: cannot size the "
                            "encoder's grid")
    return voxel_size


def grid_of(data_cfg):
    """(point_cloud_range float32 [6], voxel_size, grid_size int64 [3]) as OpenPCDet's DataProcessor sets them."""
    pcr = np.array(data_cfg.POINT_CLOUD_RANGE, dtype=np.float32)
    voxel_size = voxel_size_of(data_cfg)
    return pcr, voxel_size, voxel_grid_size(pcr, voxel_size)


@numba.njit(cache=True, nogil=True)
def _voxel_of(xyz, i, pcr, vsize, grid):
    """The voxel rule: point i's (ix, iy, iz), floor((p - min) / v) per axis in float32, and whether it is in
    the grid."""
    ix = np.int64(np.floor((xyz[i, 0] - pcr[0]) / vsize[0]))
    iy = np.int64(np.floor((xyz[i, 1] - pcr[1]) / vsize[1]))
    iz = np.int64(np.floor((xyz[i, 2] - pcr[2]) / vsize[2]))
    return ix, iy, iz, (0 <= ix) & (ix < grid[0]) & (0 <= iy) & (iy < grid[1]) & (0 <= iz) & (iz < grid[2])


@numba.njit(cache=True, nogil=True)
def _flat_cell(voxel_y, voxel_x, stride, width):
    """The cell rule: flat index cell_y * W + cell_x of voxels (y, x); arrays or scalars."""
    return (voxel_y // stride) * width + voxel_x // stride


@numba.njit(cache=True, nogil=True)
def _voxel_indices(xyz, pcr, vsize, grid):
    idx = np.empty((xyz.shape[0], 3), dtype=np.int64)
    inside = np.empty(xyz.shape[0], dtype=np.bool_)
    for i in range(xyz.shape[0]):
        idx[i, 0], idx[i, 1], idx[i, 2], inside[i] = _voxel_of(xyz, i, pcr, vsize, grid)
    return idx, inside


@numba.njit(cache=True, nogil=True)
def _point_cells(xyz, pcr, vsize, grid, stride, width):
    cells = np.empty(xyz.shape[0], dtype=np.int64)
    for i in range(xyz.shape[0]):
        ix, iy, _, ok = _voxel_of(xyz, i, pcr, vsize, grid)
        cells[i] = _flat_cell(iy, ix, stride, width) if ok else -1
    return cells


def _float32_voxel_args(points, voxel_size, point_cloud_range):
    """(xyz, range minimum, voxel size, grid size): the voxel rule's inputs, in float32 as the voxelization's."""
    pcr = np.asarray(point_cloud_range, dtype=np.float32)
    vsize = np.asarray(voxel_size, dtype=np.float32)
    xyz = np.ascontiguousarray(points[:, :3], dtype=np.float32)
    return xyz, pcr[:3].copy(), vsize, voxel_grid_size(pcr, vsize)


def point_voxel_indices(points, voxel_size, point_cloud_range):
    """(ix, iy, iz) int64 [P, 3] of each point's voxel, whether it is inside the grid, and the grid size."""
    xyz, low, vsize, grid = _float32_voxel_args(points, voxel_size, point_cloud_range)
    idx, inside = _voxel_indices(xyz, low, vsize, grid)
    return idx, inside, grid


def voxel_keys(voxel_zyx, grid_size):
    """int64 [M] one number per voxel given as (z, y, x) indices: (z * Y + y) * X + x."""
    zyx = np.asarray(voxel_zyx, dtype=np.int64).reshape(-1, 3)
    return (zyx[:, 0] * int(grid_size[1]) + zyx[:, 1]) * int(grid_size[0]) + zyx[:, 2]


def cells_per_side(grid_size, stride):
    """(W, H) BEV cells of `stride` voxels along x and y: ceil(grid / stride)."""
    return -(-int(grid_size[0]) // stride), -(-int(grid_size[1]) // stride)


@dataclass(frozen=True)
class BevCells:
    """The BEV cells of a voxel grid: `stride` x `stride` voxels each, row index y, column index x. The masking
    step's are float32 (spconv's voxelizer); the probe's are float64, `map_shape` as the encoder's map has it."""
    point_cloud_range: np.ndarray   # [6], float32 unless built with another dtype
    voxel_size: np.ndarray          # [3]
    stride: int
    map_shape: tuple = None         # (H, W); None: the cells of the voxel grid

    @classmethod
    def of(cls, point_cloud_range, voxel_size, stride, shape=None, dtype=np.float32):
        shape = None if shape is None else (int(shape[0]), int(shape[1]))
        return cls(np.asarray(point_cloud_range, dtype=dtype), np.asarray(voxel_size, dtype=dtype), int(stride),
                   shape)

    @property
    def grid_size(self):
        return voxel_grid_size(self.point_cloud_range, self.voxel_size)

    @property
    def shape(self):
        """(H, W): rows along y, columns along x, as the encoder's BEV map."""
        if self.map_shape is not None:
            return self.map_shape
        width, height = cells_per_side(self.grid_size, self.stride)
        return height, width

    @property
    def height(self):
        return self.shape[0]

    @property
    def width(self):
        return self.shape[1]

    @property
    def origin(self):
        """(x, y) of the grid's corner, as Python floats."""
        return float(self.point_cloud_range[0]), float(self.point_cloud_range[1])

    @property
    def cell_x(self):
        return float(self.cell_size[0])

    @property
    def cell_y(self):
        return float(self.cell_size[1])

    def cell_of(self, x, y):
        """Float cell coordinates (fx, fy) of metric positions, in float64."""
        x_min, y_min = self.origin
        return (np.asarray(x, np.float64) - x_min) / self.cell_x, (np.asarray(y, np.float64) - y_min) / self.cell_y

    def to_metric(self, fx, fy):
        """Metric (x, y) of float cell coordinates, in float64: the inverse of `cell_of`."""
        x_min, y_min = self.origin
        return x_min + np.asarray(fx, np.float64) * self.cell_x, y_min + np.asarray(fy, np.float64) * self.cell_y

    def inside(self, x, y):
        fx, fy = self.cell_of(x, y)
        return (fx >= 0) & (fx < self.width) & (fy >= 0) & (fy < self.height)

    @property
    def cell_size(self):
        """[2] (dx, dy) in metres, of the cells' dtype."""
        return self.voxel_size[:2] * self.stride

    @property
    def centre_height(self):
        """The z of every cell centre: the middle of the range's height (of the cells' dtype)."""
        return (self.point_cloud_range[2] + self.point_cloud_range[5]) / 2

    def flat_cell_of_voxels(self, voxel_y, voxel_x):
        """int64 flat index cell_y * W + cell_x of the cells holding voxels (y, x); the BEV-grid lookup key."""
        voxel_y, voxel_x = np.asarray(voxel_y, dtype=np.int64), np.asarray(voxel_x, dtype=np.int64)
        return _flat_cell(voxel_y, voxel_x, self.stride, self.width)

    def cell_yx(self, flat_cells):
        """(cell_y, cell_x) of flat cell indices (the inverse of `flat_cell_of_voxels`'s key)."""
        return flat_cells // self.width, flat_cells % self.width

    def point_cells(self, points):
        """int64 [P] flat cell of each point's voxel (-1 for a point outside the voxel grid)."""
        xyz, low, vsize, grid = _float32_voxel_args(points, self.voxel_size, self.point_cloud_range)
        return _point_cells(xyz, low, vsize, grid, self.stride, self.width)   # one compiled pass

    def centres(self, cell_y, cell_x, dtype=np.float32):
        """[M, 3] centres (x, y, centre_height) of the cells (cell_y[i], cell_x[i])."""
        pcr, cell = self.point_cloud_range, self.cell_size
        cell_x, cell_y = np.asarray(cell_x), np.asarray(cell_y)
        return np.stack([pcr[0] + (cell_x + 0.5) * cell[0], pcr[1] + (cell_y + 0.5) * cell[1],
                         np.full(cell_x.shape, self.centre_height)], axis=-1).astype(dtype)

    def target_scale(self, coord_target, dtype=np.float32):
        """Per-axis divisor of a point's offset to its cell centre (see `target_scale`)."""
        pcr = self.point_cloud_range
        return target_scale(coord_target, [self.cell_size[0], self.cell_size[1], pcr[5] - pcr[2]], dtype)


def voxel_centres(voxel_zyx, voxel_size, point_cloud_range, dtype=np.float64):
    """[M, 3] (x, y, z) centres of fine voxels given as (z, y, x) indices."""
    vsize = np.asarray(voxel_size, dtype=np.float64)
    pcr = np.asarray(point_cloud_range, dtype=np.float64)
    xyz = np.asarray(voxel_zyx, dtype=np.float64).reshape(-1, 3)[:, ::-1]
    return (pcr[:3] + (xyz + 0.5) * vsize).astype(dtype)


def target_scale(coord_target, normalized_scale, dtype=np.float32):
    """[3] divisors of (dx, dy, dz) for a COORD_TARGET (the schema checks the name): `normalized_scale` as given
    (normalized), its x entry on every axis (isotropic), or ones (absolute, metres)."""
    if coord_target == "absolute":
        return np.ones(3, dtype=dtype)
    scale = np.asarray(normalized_scale, dtype=dtype)
    if coord_target == "isotropic":
        return np.full(3, scale[0], dtype=dtype)
    return scale


def to_target(points_xyz, centres, scale):
    """Target coordinates of points (offsets to their centres, divided by scale)."""
    return (np.asarray(points_xyz) - centres) / scale


def voxel_targets(points_xyz, voxel_zyx, voxel_size, point_cloud_range, coord_target):
    """float64 [N, 3] target coordinates of points in fine voxels (z, y, x): offsets to the voxel centres divided
    by the COORD_TARGET scale of the voxel size (VoxelMAE's targets)."""
    centres = voxel_centres(voxel_zyx, voxel_size, point_cloud_range)
    scale = target_scale(coord_target, voxel_size, np.float64)
    return to_target(np.asarray(points_xyz).astype(np.float64), centres, scale)


@numba.njit(cache=True, nogil=True)
def _grouped_targets(xyz, rows, centres, scale, hits):
    targets = np.empty((hits, 3), dtype=xyz.dtype)
    hit_rows = np.empty(hits, dtype=np.int64)
    k = 0
    for i in range(xyz.shape[0]):
        if rows[i] >= 0:
            for axis in range(3):
                targets[k, axis] = (xyz[i, axis] - centres[rows[i], axis]) / scale[axis]
            hit_rows[k] = rows[i]
            k += 1
    return targets, hit_rows


def grouped_targets(xyz, rows, centres, scale):
    """`to_target` of the points whose row is >= 0, each against `centres[row]`, in point order, in one compiled
    pass: (targets [N, 3] of xyz's dtype, their rows int64 [N]). `xyz` [P, 3] and `centres` [M, 3] float32,
    `rows` int64 [P] (-1: not a target)."""
    rows = np.ascontiguousarray(rows, dtype=np.int64)
    return _grouped_targets(np.ascontiguousarray(xyz), rows, np.ascontiguousarray(centres, dtype=xyz.dtype),
                            np.asarray(scale, dtype=xyz.dtype), int((rows >= 0).sum()))


def from_target(targets, centres, scale):
    """Metric points of target coordinates: the inverse of `to_target`."""
    return np.asarray(centres) + np.asarray(targets) * scale
