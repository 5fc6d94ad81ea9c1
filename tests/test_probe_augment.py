"""The fine-tuning probe's augmentation (`--augment`): the eight symmetries of the square BEV grid, checked against
voxelizing the turned points again, against the boxes' turned corners and facing, and against the targets drawn
again from the turned boxes; then the draw and its use in a fine-tuning run."""
import math

import numpy as np
import pytest
import torch
from easydict import EasyDict
from test_probe import _demo_cfg, tiny_scenes  # noqa: F401  (fixture)
from test_probe_finetune import _ft_opts

from pcdet_bevmae.geometry import BevCells
from pcdet_bevmae.probe import study
from pcdet_bevmae.probe.augment import NUM_SYMMETRIES, GridSymmetries
from pcdet_bevmae.probe.box_iou import rotated_iou
from pcdet_bevmae.probe.errors import ProbeError
from pcdet_bevmae.probe.targets import build_targets

R, V = 3.2, 0.2  # [-3.2, 3.2) in x and y, 0.2 m voxels: 32 x 32


def grid_dataset(pcr=(-R, -R, -1.0, R, R, 1.0), voxel=(V, V, 0.5), used=("x", "y", "z", "intensity")):
    grid = np.round((np.array(pcr[3:]) - np.array(pcr[:3])) / np.array(voxel)).astype(int)
    return EasyDict(point_cloud_range=np.array(pcr, np.float32), voxel_size=list(voxel), grid_size=grid,
                    point_feature_encoder=EasyDict(used_feature_list=list(used)))


def matrix(k):
    """The symmetry as a 2 x 2 matrix, written independently: (k % 4) turns by +90 degrees, then x -> -x."""
    a = (k % 4) * math.pi / 2
    turn = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    return (np.diag([-1.0, 1.0]) if k >= 4 else np.eye(2)) @ turn


def voxel_index(xy):
    return np.floor((xy + R) / V).astype(int)


def test_the_turned_voxels_are_the_voxels_of_the_turned_points():
    rng = np.random.default_rng(0)
    cells = rng.integers(0, 32, size=(60, 2))
    xy = -R + (cells + rng.uniform(0.1, 0.9, size=cells.shape)) * V  # well inside their voxels
    zi = rng.uniform(-0.9, 0.9, size=(60, 2))
    feats = np.column_stack([xy, zi]).astype(np.float32)
    ix, iy = voxel_index(xy).T
    batch = {"voxel_coords": torch.tensor(np.column_stack([np.zeros(60), np.ones(60), iy, ix]), dtype=torch.int32),
             "voxels": torch.tensor(np.stack([feats, np.zeros_like(feats)], axis=1)),  # one point, one padding row
             "points": torch.tensor(np.column_stack([np.zeros(60), feats]), dtype=torch.float32)}
    sym = GridSymmetries(grid_dataset())
    for k in range(NUM_SYMMETRIES):
        out = sym.batch(batch, k)
        turned = xy @ matrix(k).T
        jx, jy = voxel_index(turned).T
        assert out["voxel_coords"][:, 3].tolist() == jx.tolist() and out["voxel_coords"][:, 2].tolist() == jy.tolist()
        assert out["voxel_coords"][:, :2].tolist() == batch["voxel_coords"][:, :2].tolist()
        np.testing.assert_allclose(out["voxels"][:, 0, :2].numpy(), turned, atol=1e-5)
        np.testing.assert_array_equal(out["voxels"][:, 0, 2:].numpy(), feats[:, 2:])   # z, intensity untouched
        assert not out["voxels"][:, 1].any()                                           # padding stays zero
        np.testing.assert_allclose(out["points"][:, 1:3].numpy(), turned, atol=1e-5)
    np.testing.assert_array_equal(batch["voxels"][:, 0].numpy(), feats)                # the input is not changed


def corners(box):
    """The four BEV corners of a box (x, y, z, l, w, h, heading), sorted by row."""
    c, s = math.cos(box[6]), math.sin(box[6])
    local = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * [box[3] / 2, box[4] / 2]
    return np.array(sorted(map(tuple, np.round(box[:2] + local @ np.array([[c, s], [-s, c]]), 9))))


def test_the_turned_box_has_the_turned_corners_and_faces_the_turned_way():
    box = np.array([[1.3, -0.7, 0.4, 4.6, 1.9, 1.6, 0.35]])
    front = np.array([math.cos(0.35), math.sin(0.35)])
    for k in range(NUM_SYMMETRIES):
        out = GridSymmetries.boxes(box, k)
        turned_corners = np.array(sorted(map(tuple, np.round(corners(box[0])[:, :2] @ matrix(k).T, 9))))
        np.testing.assert_allclose(corners(out[0]), turned_corners, atol=1e-8)
        np.testing.assert_allclose(out[0, 2:6], box[0, 2:6])
        np.testing.assert_allclose([math.cos(out[0, 6]), math.sin(out[0, 6])], matrix(k) @ front, atol=1e-12)
        assert rotated_iou(out[:, [0, 1, 3, 4, 6]], box[:, [0, 1, 3, 4, 6]])[0, 0] < 1 or k == 0


def test_targets_of_the_turned_boxes_are_the_turned_targets():
    grid = BevCells.of([-R, -R, -1, R, R, 1], [V, V, 0.5], 2, dtype=np.float64)  # 16 x 16 cells of 0.4 m
    boxes = np.array([[1.3, -0.7, 0.4, 1.2, 0.6, 1.6, 0.35], [-2.1, 2.5, 0.0, 0.9, 0.9, 1.0, -1.2]])
    labels = np.array([0, 1])
    base = build_targets(grid, boxes, labels, 2, min_radius=1)
    sym = GridSymmetries(grid_dataset())
    n = grid.width
    for k in range(NUM_SYMMETRIES):
        out = sym.targets(base, k, grid, 2, min_radius=1)
        expected = np.zeros_like(base.heatmap)
        for iy in range(n):
            for ix in range(n):
                jx, jy = ix, iy
                for _ in range(k % 4):
                    jx, jy = n - 1 - jy, jx
                if k >= 4:
                    jx = n - 1 - jx
                expected[:, jy, jx] = base.heatmap[:, iy, ix]
        np.testing.assert_array_equal(out.heatmap, expected)
        assert out.centers[:, 0].tolist() == [0, 1]
        np.testing.assert_allclose(out.boxes[:, :2], boxes[:, :2] @ matrix(k).T, atol=1e-12)


def test_the_draw_is_the_seeds_and_reaches_every_symmetry():
    a = GridSymmetries.draw(400, seed=3)
    assert a == GridSymmetries.draw(400, seed=3) and a != GridSymmetries.draw(400, seed=4)
    assert sorted(set(a)) == list(range(NUM_SYMMETRIES))


def test_a_grid_that_is_not_square_and_centred_is_refused():
    with pytest.raises(ProbeError, match="--augment needs a square grid centred on the sensor"):
        GridSymmetries(grid_dataset(pcr=(0.0, -R, -1.0, 2 * R, R, 1.0)))
    with pytest.raises(ProbeError, match="--augment needs a square grid"):
        GridSymmetries(grid_dataset(voxel=(V, 2 * V, 0.5)))
    with pytest.raises(ProbeError, match="must start with x, y"):
        GridSymmetries(grid_dataset(used=("intensity", "x", "y", "z")))


def test_a_fine_tuning_run_trains_on_turned_batches(tiny_scenes, one_thread, monkeypatch):  # noqa: F811
    seed = next(s for s in range(20) if GridSymmetries.draw(3, s)[0] != 0)
    setup = study.FinetuneSetup(_demo_cfg(tiny_scenes), tiny_scenes, _ft_opts(steps=3), [2])
    seen = []
    real = GridSymmetries.batch

    def spy(self, batch, k):
        out = real(self, batch, k)
        seen.append((k, batch["voxel_coords"].clone(), out["voxel_coords"].clone()))
        return out

    monkeypatch.setattr(GridSymmetries, "batch", spy)
    plain = setup.run(2, seed)
    assert seen == []
    setup.opts.augment = True
    turned = setup.run(2, seed)
    assert [k for k, _, _ in seen] == GridSymmetries.draw(3, seed)
    k, before, after = seen[0]
    assert k != 0 and not torch.equal(before, after)
    assert turned["losses"][0] != pytest.approx(plain["losses"][0])
