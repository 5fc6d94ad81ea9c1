"""CenterPoint-style training targets on the encoder's BEV grid.

The BEV map `spatial_features` [C, H, W] has rows along y and columns along x (the encoder's indices are z, y, x).
The grid is a `geometry.BevCells` in float64, sized as the encoder's map: cell (row iy, column ix) covers x in
[x_min + ix * cell_x, x_min + (ix + 1) * cell_x) and likewise for y, with cell = BEV stride (the encoder's:
defaults.ENCODER_STRIDES) x voxel size.

Per class a heatmap is 1 at the cell holding a box center and falls off as a Gaussian around it:

    value(dx, dy) = exp(-(dx^2 + dy^2) / (2 sigma^2))    for |dx|, |dy| <= r (in cells), 0 beyond,
    r = max(min_radius, floor(sqrt(l * w) / (2 * cell))),  sigma = (2 r + 1) / 6,

i.e. the window reaches half the box's mean footprint extent (at least `min_radius` cells) and holds +-3 sigma.
(A simpler rule than CenterPoint's IoU-based radius, with the same effect: bigger boxes, wider peaks.) Where the
Gaussians of two boxes of one class overlap, the larger value is kept. The offset target of a center cell is the
center's sub-cell position (fx - ix, fy - iy) in [0, 1), fx = (x - x_min) / cell_x. The box target of a center
cell is what CenterPoint's head regresses there: z, log l, log w, log h, sin(heading), cos(heading).
"""
import math
from dataclasses import dataclass

import numpy as np


def gaussian_radius_cells(length, width, cell, min_radius=1):
    """Window half-size r in cells: half the box's mean footprint extent sqrt(l * w), at least `min_radius`."""
    return max(int(min_radius), int(math.floor(math.sqrt(max(length, 0.0) * max(width, 0.0)) / (2.0 * cell))))


def draw_gaussian(heatmap, ix, iy, radius):
    """Elementwise max of `heatmap` [H, W] with a Gaussian of window half-size `radius` peaking (1) at (iy, ix)."""
    sigma = (2 * radius + 1) / 6.0
    offsets = np.arange(-radius, radius + 1)
    dy, dx = np.meshgrid(offsets, offsets, indexing="ij")
    blob = np.exp(-(dx ** 2 + dy ** 2) / (2 * sigma ** 2))
    h, w = heatmap.shape
    y0, y1 = max(iy - radius, 0), min(iy + radius + 1, h)
    x0, x1 = max(ix - radius, 0), min(ix + radius + 1, w)
    if y0 >= y1 or x0 >= x1:
        return heatmap
    patch = blob[y0 - (iy - radius):y1 - (iy - radius), x0 - (ix - radius):x1 - (ix - radius)]
    np.maximum(heatmap[y0:y1, x0:x1], patch, out=heatmap[y0:y1, x0:x1])
    return heatmap


@dataclass
class Targets:
    heatmap: np.ndarray      # [C, H, W] float32
    centers: np.ndarray      # [K, 3] int64: class, row iy, column ix of each box inside the grid
    offsets: np.ndarray      # [K, 2] float32: (fx - ix, fy - iy)
    centers_xy: np.ndarray   # [K, 2] float64: metric x, y (the evaluation's ground truth)
    boxes: np.ndarray = None  # [K, 7] float64: x, y, z, l, w, h, heading of the same boxes
    box_targets: np.ndarray = None  # [K, 6] float32: z, log l, log w, log h, sin, cos (box_regression_targets)


BOX_CODE_SIZE = 6
MIN_SIZE = 0.05  # metres: sizes below are clamped before the log (a degenerate label gives no -inf target)


def box_regression_targets(boxes):
    """[K, 7] boxes -> [K, 6] z, log l, log w, log h, sin(heading), cos(heading)."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    sizes = np.log(np.maximum(boxes[:, 3:6], MIN_SIZE))
    return np.column_stack([boxes[:, 2], sizes, np.sin(boxes[:, 6]), np.cos(boxes[:, 6])]).astype(np.float32)


def decode_box_code(code):
    """Inverse of box_regression_targets: [P, 6] -> (z [P], sizes [P, 3], heading [P])."""
    code = np.asarray(code, dtype=np.float64).reshape(-1, BOX_CODE_SIZE)
    return code[:, 0], np.exp(np.clip(code[:, 1:4], -5.0, 5.0)), np.arctan2(code[:, 4], code[:, 5])


def build_targets(grid, boxes, labels, num_classes, min_radius=1):
    """Targets of one frame. `boxes` [K, >=6] x, y, z, l, w, h (, heading ...); `labels` [K] class indices, < 0
    for boxes of no probed class. Boxes whose center is outside the grid are left out."""
    boxes = np.asarray(boxes, dtype=np.float64)
    boxes = boxes.reshape(-1, boxes.shape[-1]) if boxes.size else np.zeros((0, 7))
    if boxes.shape[1] < 7:
        boxes = np.concatenate([boxes, np.zeros((len(boxes), 7 - boxes.shape[1]))], axis=1)
    labels = np.asarray(labels, dtype=np.int64).reshape(-1)
    heatmap = np.zeros((num_classes, grid.height, grid.width), dtype=np.float32)
    centers, offsets, kept = [], [], []
    cell = 0.5 * (grid.cell_x + grid.cell_y)
    for box, label in zip(boxes, labels):
        if label < 0 or label >= num_classes:
            continue
        if not grid.inside(box[0], box[1]):
            continue
        fx, fy = grid.cell_of(box[0], box[1])
        ix, iy = int(math.floor(fx)), int(math.floor(fy))
        radius = gaussian_radius_cells(box[3], box[4], cell, min_radius)
        draw_gaussian(heatmap[label], ix, iy, radius)
        centers.append((label, iy, ix))
        offsets.append((fx - ix, fy - iy))
        kept.append(box[:7])
    kept = np.asarray(kept, dtype=np.float64).reshape(-1, 7)
    return Targets(heatmap=heatmap, centers=np.asarray(centers, dtype=np.int64).reshape(-1, 3),
                   offsets=np.asarray(offsets, dtype=np.float32).reshape(-1, 2),
                   centers_xy=kept[:, :2].copy(), boxes=kept, box_targets=box_regression_targets(kept))
