"""Bird's-eye-view IoU of rotated boxes, in numpy (float64).

A box is (x, y, l, w, heading), OpenPCDet's convention: l runs along the heading direction, w across it, and the
heading is measured from +x toward +y. Boxes whose circumscribed circles overlap are intersected exactly: one
rectangle is clipped against the four edges of the other (Sutherland-Hodgman), all such pairs at once on
fixed-size vertex arrays, and the clipped polygon's area comes from the shoelace formula. Other pairs, and boxes
of zero area (l or w <= 0), have IoU 0.
"""
import numpy as np

# Unit corners in the box frame, counter-clockwise; scaled by (l, w) / 2 and rotated by the heading.
_UNIT_CORNERS = np.array([[1.0, -1.0], [1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0]])


def _as_boxes(boxes):
    boxes = np.asarray(boxes, dtype=np.float64)
    if boxes.ndim != 2 or boxes.shape[1] != 5:
        raise ValueError(f"boxes must be [N, 5] (x, y, l, w, heading), got shape {boxes.shape}")
    return boxes


def bev_corners(boxes):
    """[N, 5] boxes (x, y, l, w, heading) -> [N, 4, 2] corners, counter-clockwise for l, w > 0."""
    boxes = _as_boxes(boxes)
    local = _UNIT_CORNERS[None] * boxes[:, None, 2:4] / 2
    cos, sin = np.cos(boxes[:, 4])[:, None], np.sin(boxes[:, 4])[:, None]
    x = local[..., 0] * cos - local[..., 1] * sin
    y = local[..., 0] * sin + local[..., 1] * cos
    return np.stack([x, y], axis=-1) + boxes[:, None, :2]


def _candidate_pairs(boxes_a, boxes_b):
    """Index pairs of positive-area boxes whose circumscribed circles overlap."""
    radius_a = np.hypot(boxes_a[:, 2], boxes_a[:, 3]) / 2
    radius_b = np.hypot(boxes_b[:, 2], boxes_b[:, 3]) / 2
    gap = np.hypot(boxes_a[:, None, 0] - boxes_b[None, :, 0], boxes_a[:, None, 1] - boxes_b[None, :, 1])
    positive_a = (boxes_a[:, 2] > 0) & (boxes_a[:, 3] > 0)
    positive_b = (boxes_b[:, 2] > 0) & (boxes_b[:, 3] > 0)
    near = gap < radius_a[:, None] + radius_b[None, :]
    return np.nonzero(near & positive_a[:, None] & positive_b[None, :])


def _left_of(start, end, points):
    """Cross product (end - start) x (points - start): > 0 left of the directed edge. start, end [K, 2]."""
    edge = (end - start)[:, None]
    rel = points - start[:, None]
    return edge[..., 0] * rel[..., 1] - edge[..., 1] * rel[..., 0]


def _next_vertices(poly, count):
    """poly [K, C, 2] with count[k] live vertices -> each vertex's successor around its polygon."""
    nxt = (np.arange(poly.shape[1])[None] + 1) % np.maximum(count, 1)[:, None]
    return np.take_along_axis(poly, nxt[..., None], axis=1)


def _clip(poly, count, start, end):
    """One Sutherland-Hodgman step: keep the part of each polygon left of its edge start -> end.

    Each input edge emits its start vertex if inside and its crossing point if it crosses the line; the emitted
    points are compacted to the front. Returns the new polygons and their vertex counts."""
    nxt = _next_vertices(poly, count)
    side, side_next = _left_of(start, end, poly), _left_of(start, end, nxt)
    live = np.arange(poly.shape[1])[None] < count[:, None]
    inside, crosses = side >= 0, (side >= 0) != (side_next >= 0)
    t = side / np.where(crosses, side - side_next, 1.0)
    crossing = poly + t[..., None] * (nxt - poly)
    points = np.stack([poly, crossing], axis=2).reshape(len(poly), -1, 2)
    keep = np.stack([live & inside, live & crosses], axis=2).reshape(len(poly), -1)
    order = np.argsort(~keep, axis=1, kind="stable")
    new_count = keep.sum(axis=1)
    # Near-collinear vertices can add crossings in rare pairs; the width follows the largest count, not 8.
    width = max(int(new_count.max(initial=0)), 1)
    return np.take_along_axis(points, order[:, :width, None], axis=1), new_count


def _shoelace(poly, count):
    """Area of each polygon in poly [K, C, 2] with count[k] live vertices (counter-clockwise -> positive)."""
    nxt = _next_vertices(poly, count)
    live = np.arange(poly.shape[1])[None] < count[:, None]
    cross = poly[..., 0] * nxt[..., 1] - poly[..., 1] * nxt[..., 0]
    return 0.5 * np.where(live, cross, 0.0).sum(axis=1)


def _intersection_areas(corners_a, corners_b):
    """Areas of [K, 4, 2] rectangles a clipped by the matching [K, 4, 2] counter-clockwise rectangles b."""
    poly, count = corners_a, np.full(len(corners_a), 4)
    for i in range(4):
        poly, count = _clip(poly, count, corners_b[:, i], corners_b[:, (i + 1) % 4])
    return np.maximum(_shoelace(poly, count), 0.0)


def rotated_iou(boxes_a, boxes_b):
    """[N, 5] x [M, 5] boxes (x, y, l, w, heading) -> [N, M] BEV IoU."""
    boxes_a, boxes_b = _as_boxes(boxes_a), _as_boxes(boxes_b)
    iou = np.zeros((len(boxes_a), len(boxes_b)))
    ia, ib = _candidate_pairs(boxes_a, boxes_b)
    if len(ia) == 0:
        return iou
    # Coordinates relative to box a's centre keep the cross products precise far from the origin.
    origin = boxes_a[ia, None, :2]
    inter = _intersection_areas(bev_corners(boxes_a)[ia] - origin, bev_corners(boxes_b)[ib] - origin)
    area_a = boxes_a[ia, 2] * boxes_a[ia, 3]
    area_b = boxes_b[ib, 2] * boxes_b[ib, 3]
    inter = np.minimum(inter, np.minimum(area_a, area_b))
    iou[ia, ib] = inter / (area_a + area_b - inter)
    return iou
