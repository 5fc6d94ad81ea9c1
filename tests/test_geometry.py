"""geometry.py against hand-computed grids, cells and targets."""
import numpy as np
import pytest
from easydict import EasyDict

from pcdet_bevmae.geometry import (BevCells, GeometryError, cells_per_side, from_target, grid_of, grouped_targets,
                                   point_voxel_indices, target_scale, to_target, voxel_centres, voxel_grid_size,
                                   voxel_keys)

RANGE = [0.0, -3.2, -2.0, 6.4, 3.2, 4.0]
VOXEL = [0.1, 0.1, 0.15]


def test_grid_sizes_by_hand():
    assert voxel_grid_size(RANGE, VOXEL).tolist() == [64, 64, 40]
    assert voxel_grid_size([-75.2, -75.2, -2, 75.2, 75.2, 4], VOXEL).tolist() == [1504, 1504, 40]   # Waymo
    assert cells_per_side([1504, 1504, 40], 8) == (188, 188)
    assert cells_per_side([65, 60, 40], 8) == (9, 8)       # a partial cell counts, as the padded convs give


def test_grid_of_takes_the_last_grid_step_and_names_a_missing_one():
    data = EasyDict(POINT_CLOUD_RANGE=RANGE, DATA_PROCESSOR=[
        EasyDict(NAME="transform_points_to_voxels", VOXEL_SIZE=[0.2, 0.2, 0.3]),
        EasyDict(NAME="bev_mae_masking"),
        EasyDict(NAME="transform_points_to_voxels", VOXEL_SIZE=VOXEL)])
    pcr, voxel, grid = grid_of(data)
    assert pcr.dtype == np.float32 and voxel == VOXEL and grid.tolist() == [64, 64, 40]
    with pytest.raises(GeometryError, match="transform_points_to_voxels"):
        grid_of(EasyDict(POINT_CLOUD_RANGE=RANGE, DATA_PROCESSOR=[EasyDict(NAME="shuffle_points")]))


def test_point_voxels_include_the_low_edge_and_exclude_the_high_one():
    points = np.array([[0.0, -3.2, -2.0], [0.05, 0.0, 0.0], [6.4, 0.0, 0.0], [-0.01, 0.0, 0.0], [6.399, 3.199, 3.99]])
    idx, inside, grid = point_voxel_indices(points, VOXEL, RANGE)
    assert inside.tolist() == [True, True, False, False, True]
    assert idx[0].tolist() == [0, 0, 0] and idx[1].tolist() == [0, 32, 13] and idx[4].tolist() == [63, 63, 39]


def test_cell_centres_and_targets_by_hand():
    cells = BevCells.of(RANGE, VOXEL, 8)
    assert cells.shape == (8, 8)
    np.testing.assert_allclose(cells.cell_size, [0.8, 0.8], rtol=1e-6)
    # cell row y=1, column x=2: x in [1.6, 2.4), y in [-2.4, -1.6); centre height the middle of [-2, 4]
    np.testing.assert_allclose(cells.centres([1], [2]), [[2.0, -2.0, 1.0]], rtol=1e-6)
    np.testing.assert_allclose(cells.target_scale("normalized"), [0.8, 0.8, 6.0], rtol=1e-6)
    np.testing.assert_allclose(cells.target_scale("isotropic"), [0.8, 0.8, 0.8], rtol=1e-6)
    assert cells.target_scale("absolute").tolist() == [1.0, 1.0, 1.0]

    point = np.array([[2.3, -1.7, 3.4]])
    target = to_target(point, cells.centres([1], [2]), cells.target_scale("normalized"))
    np.testing.assert_allclose(target, [[0.3 / 0.8, 0.3 / 0.8, 2.4 / 6.0]], rtol=1e-5)
    np.testing.assert_allclose(from_target(target, cells.centres([1], [2]), cells.target_scale("normalized")),
                               point, rtol=1e-6)
    # the same point under each target: (0.3, 0.3, 2.4) m from the centre (2.0, -2.0, 1.0)
    for name, expected in (("normalized", [0.3 / 0.8, 0.3 / 0.8, 2.4 / 6.0]),
                           ("isotropic", [0.3 / 0.8, 0.3 / 0.8, 2.4 / 0.8]), ("absolute", [0.3, 0.3, 2.4])):
        got = to_target(point, cells.centres([1], [2]), cells.target_scale(name))
        np.testing.assert_allclose(got, [expected], rtol=1e-5, err_msg=name)


def old_probe_grid(point_cloud_range, voxel_size, stride):
    """(x_min, y_min, cell_x, cell_y) as the probe's grid computed them: float64 of the given values."""
    pcr = np.asarray(point_cloud_range, dtype=np.float64)
    voxel = np.asarray(voxel_size, dtype=np.float64)
    return float(pcr[0]), float(pcr[1]), float(voxel[0] * stride), float(voxel[1] * stride)


@pytest.mark.parametrize("pcr, voxel", [
    (np.array([-75.2, -75.2, -2, 75.2, 75.2, 4], dtype=np.float32), [0.1, 0.1, 0.15]),   # a dataset's float32 range
    ([-54.0, -54.0, -5.0, 54.0, 54.0, 3.0], [0.075, 0.075, 0.2]),
    (RANGE, np.array(VOXEL, dtype=np.float32))])
def test_float64_cells_compute_as_the_probe_grid_did(pcr, voxel):
    x_min, y_min, cell_x, cell_y = old_probe_grid(pcr, voxel, 8)
    cells = BevCells.of(pcr, voxel, 8, dtype=np.float64)
    assert (*cells.origin, cells.cell_x, cells.cell_y) == (x_min, y_min, cell_x, cell_y)
    rng = np.random.default_rng(0)
    x = rng.uniform(x_min - 5, -x_min + 5, 200)
    y = rng.uniform(y_min - 5, -y_min + 5, 200).astype(np.float32)
    fx, fy = cells.cell_of(x, y)
    assert np.array_equal(fx, (x - x_min) / cell_x) and np.array_equal(fy, (y.astype(np.float64) - y_min) / cell_y)
    mx, my = cells.to_metric(fx, fy)
    assert np.array_equal(mx, x_min + fx * cell_x) and np.array_equal(my, y_min + fy * cell_y)
    width, height = cells.width, cells.height
    inside = (fx >= 0) & (fx < width) & (fy >= 0) & (fy < height)
    assert np.array_equal(cells.inside(x, y), inside) and inside.any() and not inside.all()
    assert cells.shape == (height, width) == cells_per_side(voxel_grid_size(pcr, voxel), 8)[::-1]
    # the probe's override: the map's (H, W) wins over the voxel grid's cells
    wide = BevCells.of(pcr, voxel, 8, shape=(height + 1, width - 1), dtype=np.float64)
    assert (wide.height, wide.width) == (height + 1, width - 1) and wide.cell_x == cell_x


def test_float32_cells_stay_float32():
    cells = BevCells.of([-75.2, -75.2, -2, 75.2, 75.2, 4], [0.1, 0.1, 0.15], 8)
    assert cells.point_cloud_range.dtype == np.float32 and cells.voxel_size.dtype == np.float32
    assert cells.map_shape is None and cells.shape == (188, 188)
    cell = np.float32(0.1) * np.float32(8)
    assert cells.cell_size.dtype == np.float32 and cells.cell_size.tolist() == [cell, cell]
    assert cells.cell_x == float(cell) != 0.8                       # float32's 0.8, not float64's
    centre = cells.centres([1], [2])
    low = np.float32(-75.2)
    assert centre.dtype == np.float32
    assert centre[0].tolist() == [low + np.float32(2.5) * cell, low + np.float32(1.5) * cell,
                                  (np.float32(-2) + np.float32(4)) / np.float32(2)]
    assert cells.target_scale("normalized").tolist() == [cell, cell, np.float32(4) - np.float32(-2)]


def test_voxel_centres_and_voxel_targets_by_hand():
    centres = voxel_centres([[13, 32, 0]], VOXEL, RANGE)      # (z, y, x)
    np.testing.assert_allclose(centres, [[0.05, 0.05, -2.0 + 13.5 * 0.15]], rtol=1e-9)
    np.testing.assert_allclose(target_scale("normalized", VOXEL, np.float64), VOXEL)
    np.testing.assert_allclose(target_scale("isotropic", VOXEL, np.float64), [VOXEL[0]] * 3)


def test_voxel_keys_number_each_voxel_once():
    assert voxel_keys([[1, 2, 3], [0, 0, 9]], [10, 20, 5]).tolist() == [(1 * 20 + 2) * 10 + 3, 9]
    every = np.stack(np.meshgrid(range(5), range(20), range(10), indexing="ij"), -1).reshape(-1, 3)
    assert sorted(voxel_keys(every, [10, 20, 5]).tolist()) == list(range(1000))


def test_point_cells_follow_the_voxel_then_cell_rule():
    pcr, vsize, stride = [-4.0, -2.0, -1.0, 4.0, 2.0, 1.0], [0.1, 0.1, 0.5], 8
    cells = BevCells.of(pcr, vsize, stride)
    rng = np.random.default_rng(3)
    xyz = rng.uniform([-5, -3, -1.5], [5, 3, 1.5], (4000, 3)).astype(np.float32)
    expected = []
    for x, y, z in xyz:   # float32 as the voxelizer: floor((p - min) / v), then `stride` voxels per cell
        ix, iy, iz = (int(np.floor((np.float32(p) - np.float32(lo)) / np.float32(v)))
                      for p, lo, v in zip((x, y, z), pcr[:3], vsize))
        inside = 0 <= ix < 80 and 0 <= iy < 40 and 0 <= iz < 4
        expected.append((iy // stride) * 10 + ix // stride if inside else -1)
    assert cells.shape == (5, 10)
    assert cells.point_cells(xyz).tolist() == expected


def test_grouped_targets_are_the_targets_of_the_rows_points():
    rng = np.random.default_rng(4)
    xyz = rng.normal(size=(500, 3)).astype(np.float32)
    centres = rng.normal(size=(7, 3)).astype(np.float32)
    rows = rng.integers(-1, 7, 500)
    scale = np.array([0.8, 0.8, 6.0], dtype=np.float32)
    targets, hit_rows = grouped_targets(xyz, rows, centres, scale)
    hit = rows >= 0
    assert hit_rows.tolist() == rows[hit].tolist()
    assert targets.dtype == np.float32
    assert np.array_equal(targets, (xyz[hit] - centres[rows[hit]]) / scale)
