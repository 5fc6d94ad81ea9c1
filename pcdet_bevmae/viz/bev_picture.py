"""The BEV picture of one masked sample: visible and masked cells, the visible points, and for the masked cells
the true points against the predicted ones, in metres, north up.

`bev_layers` turns one sample of a (collated) batch_dict into plain arrays in metres; `draw_bev` draws them
with matplotlib, imported only when a picture is drawn (the `viz` extra). For VoxelMAE the units are the fine
voxels' columns instead of BEV cells.
"""
import numpy as np

from ..defaults import MASKING_STEPS
from ..geometry import (BevCells, cells_per_side, from_target, point_voxel_indices, target_scale, voxel_centres,
                        voxel_keys, voxel_size_of)

EMPTY, VISIBLE, MASKED = 0, 1, 2
SIDE_VOXEL_ROWS = 8     # VoxelMAE's side view: a strip of 8 voxel rows (one BEV cell of the stock encoders)
SIDE_HEIGHT = 0.4       # the side view's height, as a fraction of the picture's width
COLOURS = {
    "empty": "#ffffff",
    "visible": "#d7d7d7",
    "masked": "#ffd6a0",
    "visible_points": "#5a5a5a",
    "true_points": "#1e5ae6",
    "pred_points": "#e11e1e",
}


class MissingVizExtra(ImportError):
    pass


def require_matplotlib():
    try:
        import matplotlib
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
        from matplotlib.patches import Patch
    except ImportError as err:
        raise MissingVizExtra(f"the BEV picture needs matplotlib ({err}); install the viz extra: "
                              "pip install -e '.[viz]' (or pip install 'matplotlib>=3.6')") from None
    return matplotlib, Figure, FigureCanvasAgg, Patch


def _numpy(value):
    if hasattr(value, "detach"):
        value = value.detach().cpu()
        if value.is_floating_point():
            value = value.float()
        value = value.numpy()
    return np.asarray(value)


def _rows_of_sample(batch_dict, key, index):
    """The rows of a batch-indexed key (first column) that belong to sample `index`, and that column's mask."""
    table = _numpy(batch_dict[key])
    mine = table[:, 0].astype(np.int64) == index
    return table[mine, 1:], mine


def _bev_units(step, batch_dict, index, pcr, vsize):
    """BEV-MAE's masked units of sample `index`: its masked BEV cells."""
    cells = BevCells.of(pcr, vsize, step.BEV_STRIDE)
    masked_yx, mine = _rows_of_sample(batch_dict, "bev_mask_cells", index)       # (y, x)
    masked_yx = masked_yx.astype(np.int64)
    return {"stride": cells.stride, "units": "cells", "masked_yx": masked_yx, "mine": mine,
            "centres": cells.centres(masked_yx[:, 0], masked_yx[:, 1], np.float64),
            "scale": cells.target_scale(step.COORD_TARGET, np.float64),
            "keys": ("bev_mask_points", "bev_mask_point_cell", "bevmae_pred_points")}


def _voxel_units(step, batch_dict, index, pcr, vsize):
    """VoxelMAE's masked units of sample `index`: its masked fine voxels, drawn as their columns."""
    masked, mine = _rows_of_sample(batch_dict, "voxel_mask_coords", index)       # (z, y, x)
    masked = masked.astype(np.int64)
    return {"stride": 1, "units": "voxel columns", "masked_yx": masked[:, 1:3], "masked_zyx": masked, "mine": mine,
            "centres": voxel_centres(masked, vsize, pcr), "scale": target_scale(step.COORD_TARGET, vsize, np.float64),
            "keys": ("voxel_mask_points", "voxel_mask_point_voxel", "voxelmae_pred_points")}


def _hidden_points(units, classes, point_idx, grid):
    """Whether each (in-grid) point lies in a masked unit."""
    if "masked_zyx" in units:   # VoxelMAE: a point is hidden when its own voxel is masked
        return np.isin(voxel_keys(point_idx[:, ::-1], grid), voxel_keys(units["masked_zyx"], grid))
    stride = units["stride"]
    return classes[point_idx[:, 1] // stride, point_idx[:, 0] // stride] == MASKED


def _true_and_predicted(units, batch_dict):
    """Metric (x, y, z) of the sample's target points and, when the batch holds predictions, of the predicted
    ones, each with the index of its masked unit (0..M-1 in the sample's order)."""
    target_key, row_key, pred_key = units["keys"]
    mine, centres, scale = units["mine"], units["centres"], units["scale"]
    # target rows are numbered over the whole batch: renumber to this sample's masked units
    first_row = int(np.argmax(mine)) if mine.any() else 0
    rows = _numpy(batch_dict[row_key]).astype(np.int64)
    own = (rows >= first_row) & (rows < first_row + len(centres))
    targets = _numpy(batch_dict[target_key])[own].astype(np.float64)
    true_unit = rows[own] - first_row
    true_xyz = from_target(targets, centres[true_unit], scale)
    pred_xyz, pred_unit = np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    if pred_key in batch_dict:
        pred = _numpy(batch_dict[pred_key])[mine].astype(np.float64)
        pred_xyz = from_target(pred, centres[:, None, :], scale).reshape(-1, 3)
        pred_unit = np.repeat(np.arange(len(centres)), pred.shape[1])
    return true_xyz, true_unit, pred_xyz, pred_unit


def bev_layers(cfg, batch_dict, index=0):
    """Sample `index` of a collated batch_dict (numpy or tensors; predictions optional) as a dict of arrays:
    range (x0, y0, x1, y1) and unit (dx, dy) in metres, classes [H, W] (EMPTY / VISIBLE / MASKED, row 0 at y0),
    visible_points [P, 2] (points outside masked units), true_points [T, 2], pred_points [K, 2] (empty without
    predictions), and units ('cells' or 'voxel columns'). `cfg` is a checked config (schema.validate_config)."""
    data = cfg.DATA_CONFIG
    pcr = np.asarray(data.POINT_CLOUD_RANGE, dtype=np.float64)
    vsize = np.asarray(voxel_size_of(data), dtype=np.float64)
    steps = {s.NAME: s for s in data.DATA_PROCESSOR}
    if cfg.MODEL.NAME == "VoxelMAE":
        units = _voxel_units(steps[MASKING_STEPS["VoxelMAE"]], batch_dict, index, pcr, vsize)
    else:
        units = _bev_units(steps[MASKING_STEPS["BEVMAE"]], batch_dict, index, pcr, vsize)
    stride = units["stride"]
    points, _ = _rows_of_sample(batch_dict, "points", index)
    visible_coords, _ = _rows_of_sample(batch_dict, "voxel_coords", index)          # (z, y, x)
    visible_coords = visible_coords.astype(np.int64)

    point_idx, inside, grid = point_voxel_indices(points, vsize, pcr)
    width, height = cells_per_side(grid, stride)
    classes = np.full((height, width), EMPTY, dtype=np.int8)
    classes[visible_coords[:, 1] // stride, visible_coords[:, 2] // stride] = VISIBLE
    classes[units["masked_yx"][:, 0], units["masked_yx"][:, 1]] = MASKED
    hidden = _hidden_points(units, classes, point_idx[inside], grid)
    visible_xyz = points[inside][~hidden][:, :3].astype(np.float64)
    true_xyz, true_unit, pred_xyz, pred_unit = _true_and_predicted(units, batch_dict)
    layers = {"range": (pcr[0], pcr[1], pcr[3], pcr[4]), "z_range": (pcr[2], pcr[5]),
              "unit": tuple(vsize[:2] * stride), "classes": classes, "visible_points": visible_xyz[:, :2],
              "true_points": true_xyz[:, :2], "pred_points": pred_xyz[:, :2], "units": units["units"]}
    layers["side"] = side_strip(layers, units["masked_yx"], visible_xyz, true_xyz, true_unit, pred_xyz, pred_unit,
                                rows=1 if stride > 1 else SIDE_VOXEL_ROWS)
    return layers


def side_strip(layers, masked_yx, visible_xyz, true_xyz, true_unit, pred_xyz, pred_unit, rows=1):
    """The side view: (x, z) of the points in one strip of `rows` unit rows along x, the strip whose masked units
    hold the most true points (the lowest such row on ties). True and predicted points of the strip's masked
    units; visible points whose y falls in the strip. `y` is the strip's (y0, y1) in metres (None: nothing
    masked)."""
    empty = np.zeros((0, 2))
    band = masked_yx[:, 0] // rows if len(masked_yx) else np.zeros(0, dtype=np.int64)
    if len(true_unit) == 0:
        return {"y": None, "visible": empty, "true": empty, "pred": empty}
    counts = np.bincount(band[true_unit])
    chosen = int(np.argmax(counts))
    dy = layers["unit"][1]
    y0 = layers["range"][1] + chosen * rows * dy
    in_band = band == chosen
    visible = visible_xyz[(visible_xyz[:, 1] >= y0) & (visible_xyz[:, 1] < y0 + rows * dy)]
    return {"y": (y0, y0 + rows * dy), "visible": visible[:, [0, 2]], "true": true_xyz[in_band[true_unit]][:, [0, 2]],
            "pred": pred_xyz[in_band[pred_unit]][:, [0, 2]] if len(pred_unit) else empty}


def draw_bev(layers, title=None, inches=8.0, dpi=120):
    """A matplotlib Figure (not attached to pyplot) of `bev_layers(...)`: inches x inches at `dpi`."""
    matplotlib, Figure, FigureCanvasAgg, Patch = require_matplotlib()
    from matplotlib.colors import BoundaryNorm, ListedColormap

    fig = Figure(figsize=(inches, inches * (1 + SIDE_HEIGHT)), dpi=dpi)
    FigureCanvasAgg(fig)
    ax, side_ax = fig.subplots(2, 1, gridspec_kw={"height_ratios": [1, SIDE_HEIGHT]})
    x0, y0, x1, y1 = layers["range"]
    classes = layers["classes"]
    ny, nx = classes.shape
    cmap = ListedColormap([COLOURS["empty"], COLOURS["visible"], COLOURS["masked"]])
    ax.imshow(classes, origin="lower", cmap=cmap, norm=BoundaryNorm([-0.5, 0.5, 1.5, 2.5], 3),
              extent=(x0, x0 + nx * layers["unit"][0], y0, y0 + ny * layers["unit"][1]),
              interpolation="nearest", zorder=0)
    dots = (("visible_points", "visible points", 1.0),
            ("true_points", "true points of masked " + layers["units"], 2.0),
            ("pred_points", "predicted points", 2.0))
    for key, label, size in dots:
        xy = np.asarray(layers[key]).reshape(-1, 2)
        ax.scatter(xy[:, 0], xy[:, 1], s=size, c=COLOURS[key], linewidths=0, label=f"{label} ({len(xy)})",
                   gid=key, zorder=1)
    masked = int((classes == MASKED).sum())
    visible = int((classes == VISIBLE).sum())
    handles = [Patch(facecolor=COLOURS["visible"], edgecolor="#999999",
                     label=f"visible {layers['units']} ({visible})"),
               Patch(facecolor=COLOURS["masked"], edgecolor="#999999",
                     label=f"masked {layers['units']} ({masked})")]
    handles += ax.get_legend_handles_labels()[0]
    ax.legend(handles=handles, loc="upper right", fontsize=8, markerscale=4, framealpha=0.75)
    ax.set_xlim(x0, x1)
    ax.set_ylim(y0, y1)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    if title:
        ax.set_title(title, fontsize=10)
    _draw_side(side_ax, layers, ax)
    fig.tight_layout()
    return fig


def _draw_side(side_ax, layers, bev_ax):
    """z against x for the side strip (`side_strip`), the strip outlined on the BEV axes."""
    side = layers["side"]
    x0, _, x1, _ = layers["range"]
    z0, z1 = layers["z_range"]
    if side["y"] is not None:
        bev_ax.axhspan(side["y"][0], side["y"][1], fill=False, edgecolor="#333333", lw=0.8, ls="--", zorder=2)
    for key, colour, size in (("visible", "visible_points", 1.5), ("true", "true_points", 3.0),
                              ("pred", "pred_points", 3.0)):
        xz = np.asarray(side[key]).reshape(-1, 2)
        side_ax.scatter(xz[:, 0], xz[:, 1], s=size, c=COLOURS[colour], linewidths=0, gid="side_" + key)
    side_ax.set_xlim(x0, x1)
    side_ax.set_ylim(z0, z1)
    side_ax.set_xlabel("x [m]")
    side_ax.set_ylabel("z [m]")
    where = "nothing masked" if side["y"] is None else f"y in [{side['y'][0]:.1f}, {side['y'][1]:.1f}) m"
    side_ax.set_title(f"side view of the dashed strip ({where}): z against x, height stretched", fontsize=8)


def figure_rgb(fig):
    """uint8 [H, W, 3] of a figure drawn by its Agg canvas."""
    fig.canvas.draw()
    return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()


def save_png(fig, path):
    """The figure as a PNG at `path`, written beside it first and renamed, so a reader never sees half a file."""
    from pathlib import Path

    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    fig.savefig(tmp, format="png")
    tmp.replace(path)
    return path
