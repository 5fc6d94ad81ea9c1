"""The BEV picture (pcdet_bevmae/viz/bev_picture.py) and tools/visualize.py: what is drawn where, in metres,
against hand-made frames and against the raw points of frames through the real pipeline.

Geometry: the conftest's tiny range (0..6.4 m, 0.1 x 0.1 x 0.15 m voxels, z in [-2, 4]; 8 x 8 cells of 0.8 m).
"""
import sys

import numpy as np
import pytest
import yaml
from matplotlib.colors import to_rgb
from matplotlib.image import imread

from conftest import REPO, make_tiny_cfg, run_python
from pcdet_bevmae.config import to_plain
from pcdet_bevmae.datasets.dataset import collate_batch
from pcdet_bevmae.schema import validate_config
from pcdet_bevmae.viz.bev_picture import (COLOURS, MASKED, VISIBLE, MissingVizExtra, bev_layers,
                                          draw_bev, save_png)
from test_ablations import tiny_voxel_cfg
from test_models import ListDataset, build_model, random_scans

CELL, Z_CENTRE, Z_EXTENT = 0.8, 1.0, 6.0


def voxel_of(x, y, z):
    return int(np.floor(x / 0.1)), int(np.floor(y / 0.1)), int(np.floor((z + 2.0) / 0.15))


def hand_made_batch():
    """Two samples; sample 1 holds points a, c (visible cells (0, 0) and (7, 6)), b and e (masked cells (2, 4)
    and (5, 1)) and d (outside the range). Sample 0 is there to be left out."""
    a, b, c, d, e = (0.15, 0.25, 0.0), (3.3, 1.7, 0.5), (5.0, 6.3, -1.0), (7.0, 1.0, 0.0), (1.1, 4.5, 2.0)
    points = [(0, 0.5, 0.5, 0.0)] + [(1, *p) for p in (a, b, c, d, e)]
    points = np.array([p + (0.3, 0.1) for p in points], dtype=np.float32)
    coords = [(0, *voxel_of(0.5, 0.5, 0.0)[::-1])] + [(1, *voxel_of(*p)[::-1]) for p in (a, b, c, e)]

    def offset(p, cell_y, cell_x):
        centre = ((cell_x + 0.5) * CELL, (cell_y + 0.5) * CELL, Z_CENTRE)
        return [(p[0] - centre[0]) / CELL, (p[1] - centre[1]) / CELL, (p[2] - centre[2]) / Z_EXTENT]

    batch = {
        "points": points,
        "voxel_coords": np.array(coords, dtype=np.int32),                    # (b, z, y, x)
        "bev_mask_cells": np.array([(0, 3, 3), (1, 2, 4), (1, 5, 1)], dtype=np.int32),
        "bev_mask_points": np.array([[0.1, 0.1, 0.1], [0.2, 0.2, 0.2], offset(b, 2, 4), offset(e, 5, 1)],
                                    dtype=np.float32),
        "bev_mask_point_cell": np.array([0, 0, 1, 2], dtype=np.int64),       # rows over the whole batch
        "bevmae_pred_points": np.array([[[0.3, 0.3, 0.0], [0.3, 0.3, 0.0]],
                                        [[0.0, 0.0, 0.0], [0.5, 0.5, 0.0]],
                                        [[-0.5, -0.5, 0.3], [0.25, 0.0, -0.2]]], dtype=np.float32),
        "batch_size": 2,
    }
    expected = {
        "visible_points": [(0.15, 0.25), (5.0, 6.3)],
        "true_points": [(3.3, 1.7), (1.1, 4.5)],
        # cell centre + offset x cell size: (3.6, 2.0), (3.6 + 0.4, 2.0 + 0.4); (1.2 - 0.4, 4.4 - 0.4), (1.2 + 0.2, 4.4)
        "pred_points": [(3.6, 2.0), (4.0, 2.4), (0.8, 4.0), (1.4, 4.4)],
    }
    classes = np.zeros((8, 8), dtype=np.int8)
    classes[0, 0] = classes[7, 6] = VISIBLE
    classes[2, 4] = classes[5, 1] = MASKED
    expected["classes"] = classes
    return batch, expected


@pytest.fixture(scope="module")
def bev_cfg():
    return validate_config(make_tiny_cfg(ratio=0.5))


def test_layers_of_a_hand_made_frame_are_in_metres(bev_cfg):
    batch, want = hand_made_batch()
    layers = bev_layers(bev_cfg, batch, index=1)
    assert layers["range"] == pytest.approx((0.0, 0.0, 6.4, 6.4))
    assert layers["unit"] == pytest.approx((0.8, 0.8))
    np.testing.assert_array_equal(layers["classes"], want["classes"])
    for key in ("visible_points", "true_points", "pred_points"):
        np.testing.assert_allclose(layers[key], want[key], atol=1e-5, err_msg=key)


def test_layers_of_absolute_targets_are_metres_from_the_cell_centre():
    cfg = validate_config(make_tiny_cfg(ratio=0.5, coord_target="absolute"))
    batch, want = hand_made_batch()
    batch["bev_mask_points"] = np.array([[0, 0, 0], [0, 0, 0], [3.3 - 3.6, 1.7 - 2.0, 0.5 - 1.0],
                                         [1.1 - 1.2, 4.5 - 4.4, 1.0]], dtype=np.float32)
    batch["bevmae_pred_points"] = np.array([[[0, 0, 0]] * 2, [[0.1, -0.2, 0]] * 2, [[-0.3, 0.35, 0]] * 2],
                                           dtype=np.float32)
    layers = bev_layers(cfg, batch, index=1)
    np.testing.assert_allclose(layers["true_points"], want["true_points"], atol=1e-5)
    np.testing.assert_allclose(layers["pred_points"], [(3.7, 1.8)] * 2 + [(0.9, 4.75)] * 2, atol=1e-5)


def test_the_figure_plots_the_hand_made_frame(bev_cfg, tmp_path):
    batch, want = hand_made_batch()
    fig = draw_bev(bev_layers(bev_cfg, batch, index=1), title="hand-made", inches=4, dpi=50)
    ax = fig.axes[0]
    assert ax.get_xlabel() == "x [m]" and ax.get_ylabel() == "y [m]"
    assert ax.get_xlim() == pytest.approx((0, 6.4)) and ax.get_ylim() == pytest.approx((0, 6.4))
    (image,) = ax.get_images()
    np.testing.assert_array_equal(np.asarray(image.get_array()), want["classes"])
    assert image.get_extent() == pytest.approx([0, 6.4, 0, 6.4])
    scatters = {c.get_gid(): np.asarray(c.get_offsets()) for c in ax.collections}
    for key in ("visible_points", "true_points", "pred_points"):
        np.testing.assert_allclose(scatters[key], want[key], atol=1e-5, err_msg=key)
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels == ["visible cells (2)", "masked cells (2)", "visible points (2)",
                      "true points of masked cells (2)", "predicted points (4)"]

    png = save_png(fig, tmp_path / "bev.png")
    assert not list(tmp_path.glob("*.tmp"))
    pixels = imread(png)[..., :3]
    assert pixels.shape == (280, 200, 3)            # 4 inches x 50 dpi wide, the side view below: 1.4 x as tall
    fig.canvas.draw()
    # probes at least 0.2 m from every point and cell edge, away from the legend (upper right)
    for (x, y), name in (((3.8, 1.85), "masked"), ((0.6, 0.6), "visible"), ((2.8, 2.8), "empty"),
                         ((0.9, 4.1), "masked")):
        col, row = ax.transData.transform((x, y))
        got = pixels[int(280 - row), int(col)]
        np.testing.assert_allclose(got, to_rgb(COLOURS[name]), atol=1 / 255, err_msg=f"{name} at {(x, y)}")


def test_the_side_view_shows_height_of_the_strip_with_most_masked_points(bev_cfg):
    """A second true point in masked cell (5, 1) makes its row the strip: y in [4.0, 4.8); z against x of its
    true points (e, and the added one) and of that cell's predictions, worked out by hand from the offsets."""
    batch, _ = hand_made_batch()
    added = (0.9, 4.3, -1.5)          # in cell (5, 1): centre (1.2, 4.4, 1.0)
    batch["bev_mask_points"] = np.concatenate([batch["bev_mask_points"], np.array(
        [[(added[0] - 1.2) / CELL, (added[1] - 4.4) / CELL, (added[2] - 1.0) / Z_EXTENT]], dtype=np.float32)])
    batch["bev_mask_point_cell"] = np.append(batch["bev_mask_point_cell"], 2)
    layers = bev_layers(bev_cfg, batch, index=1)
    side = layers["side"]
    assert side["y"] == pytest.approx((4.0, 4.8))
    np.testing.assert_allclose(sorted_rows(side["true"]), sorted_rows([(1.1, 2.0), (0.9, -1.5)]), atol=1e-5)
    # predictions of cell (5, 1): (-0.5, -0.5, 0.3) and (0.25, 0, -0.2) times (0.8, 0.8, 6) from the centre
    np.testing.assert_allclose(sorted_rows(side["pred"]), sorted_rows([(0.8, 2.8), (1.4, -0.2)]), atol=1e-5)
    assert len(side["visible"]) == 0
    fig = draw_bev(layers, inches=4, dpi=50)
    side_ax = fig.axes[1]
    assert side_ax.get_xlabel() == "x [m]" and side_ax.get_ylabel() == "z [m]"
    assert side_ax.get_ylim() == pytest.approx((-2.0, 4.0))
    scatters = {c.get_gid(): np.asarray(c.get_offsets()) for c in side_ax.collections}
    np.testing.assert_allclose(sorted_rows(scatters["side_pred"]), sorted_rows(side["pred"]))


def test_the_side_view_keeps_height_under_isotropic_targets():
    """Isotropic targets divide dz by the cell's x size (0.8), not the range height: the same metric z back."""
    cfg = validate_config(make_tiny_cfg(ratio=0.5, coord_target="isotropic"))
    batch, _ = hand_made_batch()
    b, e = (3.3, 1.7, 0.5), (1.1, 4.5, 2.0)
    batch["bev_mask_points"] = np.array([[0, 0, 0], [0, 0, 0], [(b[0] - 3.6) / CELL, (b[1] - 2.0) / CELL,
                                         (b[2] - 1.0) / CELL], [(e[0] - 1.2) / CELL, (e[1] - 4.4) / CELL,
                                         (e[2] - 1.0) / CELL]], dtype=np.float32)
    layers = bev_layers(cfg, batch, index=1)
    np.testing.assert_allclose(layers["side"]["true"], [(3.3, 0.5)], atol=1e-5)   # tie: the lower row, cell (2, 4)
    # predictions (0, 0, 0) and (0.5, 0.5, 0) of cell (2, 4) sit at the centre's height, 1.0 m
    np.testing.assert_allclose(sorted_rows(layers["side"]["pred"]), [(3.6, 1.0), (4.0, 1.0)], atol=1e-5)


def cells_of(xy):
    return [(int(np.floor(y / CELL)), int(np.floor(x / CELL))) for x, y in xy]


def sorted_rows(a):
    a = np.asarray(a, dtype=np.float64).reshape(-1, 2)
    return a[np.lexsort((a[:, 1], a[:, 0]))]


def test_layers_of_a_processed_frame_match_its_raw_points(bev_cfg, processor_for, process):
    """Through the real masking step: true points are the raw points of masked cells, the others visible."""
    scan = random_scans(1, k=20, seed=18)[0]
    sample = process(processor_for(bev_cfg, training=False), scan, key=(0, 0, 0))
    batch = collate_batch([sample])
    num_masked = len(sample["bev_mask_cells"])
    batch["bevmae_pred_points"] = np.zeros((num_masked, 3, 3), dtype=np.float32)
    layers = bev_layers(bev_cfg, batch, index=0)

    masked = {(int(y), int(x)) for y, x in sample["bev_mask_cells"]}
    raw = scan[:, :2].astype(np.float64)
    in_masked = np.array([c in masked for c in cells_of(raw)])
    assert num_masked == 10 and in_masked.any() and not in_masked.all()
    np.testing.assert_allclose(sorted_rows(layers["true_points"]), sorted_rows(raw[in_masked]), atol=1e-4)
    np.testing.assert_allclose(sorted_rows(layers["visible_points"]), sorted_rows(raw[~in_masked]), atol=1e-6)
    centres = [((x + 0.5) * CELL, (y + 0.5) * CELL) for y, x in sorted(masked)]
    np.testing.assert_allclose(sorted_rows(layers["pred_points"]), sorted_rows(np.repeat(centres, 3, axis=0)),
                               atol=1e-5)
    classes = np.zeros((8, 8), dtype=np.int8)
    for c in set(cells_of(raw)):
        classes[c] = MASKED if c in masked else VISIBLE
    np.testing.assert_array_equal(layers["classes"], classes)


def test_voxel_mae_layers_hide_the_points_of_masked_voxels(processor_for, process):
    cfg = tiny_voxel_cfg(ratio=0.5)
    scan = random_scans(1, k=6, seed=4, per_cell=20)[0]
    sample = process(processor_for(cfg, training=False), scan, key=(0, 0, 0))
    batch = collate_batch([sample])
    layers = bev_layers(cfg, batch, index=0)
    assert layers["units"] == "voxel columns" and layers["classes"].shape == (64, 64)
    assert len(layers["pred_points"]) == 0                  # no predictions given

    masked = {tuple(int(v) for v in zyx) for zyx in sample["voxel_mask_coords"]}
    raw = scan[:, :3].astype(np.float64)
    voxels = [voxel_of(*p) for p in raw]
    in_masked = np.array([(iz, iy, ix) in masked for ix, iy, iz in voxels])
    assert in_masked.any() and not in_masked.all()
    np.testing.assert_allclose(sorted_rows(layers["true_points"]), sorted_rows(raw[in_masked, :2]), atol=1e-4)
    np.testing.assert_allclose(sorted_rows(layers["visible_points"]), sorted_rows(raw[~in_masked, :2]), atol=1e-6)
    classes = np.zeros((64, 64), dtype=np.int8)
    for (ix, iy, iz), hidden in zip(voxels, in_masked):
        if not hidden:
            classes[iy, ix] = VISIBLE
    for _, iy, ix in masked:
        classes[iy, ix] = MASKED
    np.testing.assert_array_equal(layers["classes"], classes)


def test_drawing_without_matplotlib_names_the_viz_extra(bev_cfg, monkeypatch):
    batch, _ = hand_made_batch()
    layers = bev_layers(bev_cfg, batch, index=1)          # the arrays need numpy only
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    with pytest.raises(MissingVizExtra, match=r"viz.*extra|\[viz\]"):
        draw_bev(layers)


def without_base_keys(node):
    if isinstance(node, dict):
        return {k: without_base_keys(v) for k, v in node.items() if k != "_BASE_CONFIG_"}
    return node


@pytest.mark.parametrize("variant", ["bev", "voxel"])
def test_visualize_cli_writes_a_png(variant, tmp_path, one_thread):
    from pcdet_bevmae.checkpoints.files import checkpoint_state, save_checkpoint

    cfg = make_tiny_cfg(ratio=0.5) if variant == "bev" else tiny_voxel_cfg(ratio=0.5)
    cfg_file = tmp_path / "tiny.yaml"
    cfg_file.write_text(yaml.safe_dump(without_base_keys(to_plain(cfg))))
    scan = random_scans(1, k=20, seed=17)[0]
    np.save(tmp_path / "frame.npy", scan)
    save_checkpoint(checkpoint_state(build_model(cfg, ListDataset(cfg, [scan], training=False))),
                    tmp_path / "ckpt.pth")
    out = tmp_path / "bev.png"
    proc = run_python(REPO / "tools" / "visualize.py", ["--ckpt", tmp_path / "ckpt.pth", "--cfg_file", cfg_file,
                                                        "--frame", tmp_path / "frame.npy", "--out", out,
                                                        "--inches", "5", "--dpi", "60"], cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    pixels = imread(out)[..., :3]
    assert pixels.shape == (420, 300, 3)        # 5 x 60 px wide; the side view below makes it 1.4 x as tall
    colours = {tuple(np.round(c * 255).astype(int)) for c in pixels.reshape(-1, 3)}
    for name in ("masked", "visible", "empty"):
        assert tuple(int(round(255 * v)) for v in to_rgb(COLOURS[name])) in colours, name
    assert f"{out}: 300 x 420 px" in proc.stdout
    if variant == "bev":   # 20 occupied cells, half masked; 20 predictions per masked cell
        assert "10 masked and 10 visible cells" in proc.stdout and "200 predicted" in proc.stdout
    else:
        assert "voxel columns" in proc.stdout


def test_visualize_cli_refuses_a_bad_size(tmp_path):
    proc = run_python(REPO / "tools" / "visualize.py", ["--ckpt", "x", "--cfg_file", "y", "--frame", "z", "--dpi", "0"],
                      cwd=tmp_path)
    assert proc.returncode == 2 and "--dpi 0" in proc.stderr
