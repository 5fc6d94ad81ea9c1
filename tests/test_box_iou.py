"""box_iou.py against boxes with IoUs worked out by hand, shapely's exact polygon intersection and a fine-grid
area estimate written here (point-in-box tests in each box's own frame, no corners involved)."""
import math

import numpy as np
import pytest

from pcdet_bevmae.probe.box_iou import bev_corners, rotated_iou

try:
    from shapely.geometry import Polygon
except ImportError:     # the grid estimate below still runs
    Polygon = None


def iou1(a, b):
    return float(rotated_iou(np.array([a], float), np.array([b], float))[0, 0])


def random_boxes(rng, n, spread=3.0):
    """Boxes (x, y, l, w, heading) a few metres apart, so most pairs overlap partly."""
    centres = rng.uniform(-spread, spread, (n, 2))
    sizes = rng.uniform(0.5, 5.0, (n, 2))
    return np.concatenate([centres, sizes, rng.uniform(-math.pi, math.pi, (n, 1))], axis=1)


def test_corners_by_hand():
    # l = 4 along +y (heading 90 deg), w = 2 along x; counter-clockwise from the front-right corner.
    corners = bev_corners(np.array([[1.0, 2.0, 4.0, 2.0, math.pi / 2]]))[0]
    np.testing.assert_allclose(corners, [[2, 4], [0, 4], [0, 0], [2, 0]], atol=1e-12)
    corners = bev_corners(np.array([[0.0, 0.0, 4.0, 2.0, 0.0]]))[0]
    np.testing.assert_allclose(corners, [[2, -1], [2, 1], [-2, 1], [-2, -1]])


def test_corners_are_counter_clockwise_with_the_box_area():
    boxes = random_boxes(np.random.default_rng(0), 50)
    c = bev_corners(boxes)
    signed = 0.5 * (c[:, :, 0] * np.roll(c[:, :, 1], -1, 1) - c[:, :, 1] * np.roll(c[:, :, 0], -1, 1)).sum(1)
    np.testing.assert_allclose(signed, boxes[:, 2] * boxes[:, 3], rtol=1e-12)


def test_identical_disjoint_and_touching_boxes():
    box = [0.0, 0.0, 2.0, 2.0, 0.0]
    assert iou1(box, box) == pytest.approx(1.0, abs=1e-12)
    assert iou1([5.0, -1.0, 3.0, 1.5, 0.7], [5.0, -1.0, 3.0, 1.5, 0.7]) == pytest.approx(1.0, abs=1e-12)
    assert iou1(box, [10.0, 0.0, 2.0, 2.0, 0.3]) == 0.0
    assert iou1(box, [2.5, 0.0, 2.0, 2.0, 0.0]) == 0.0               # circles overlap, boxes do not
    assert iou1(box, [2.0, 0.0, 2.0, 2.0, 0.0]) == pytest.approx(0.0, abs=1e-12)      # along an edge
    assert iou1(box, [2.0, 0.5, 2.0, 2.0, 0.0]) == pytest.approx(0.0, abs=1e-12)      # along part of an edge
    assert iou1(box, [2.0, 2.0, 2.0, 2.0, 0.0]) == pytest.approx(0.0, abs=1e-12)      # at a corner
    diamond = [1.0 + math.sqrt(2), 0.0, 2.0, 2.0, math.pi / 4]                        # corner on an edge
    assert iou1(box, diamond) == pytest.approx(0.0, abs=1e-12)


def test_rotated_by_90_degrees_about_the_centre():
    # 2x1 against 1x2: the 1x1 centre square overlaps, union 2 + 2 - 1.
    assert iou1([3.0, 4.0, 2.0, 1.0, 0.2], [3.0, 4.0, 2.0, 1.0, 0.2 + math.pi / 2]) == pytest.approx(1 / 3, abs=1e-12)


def test_square_against_itself_rotated_by_45_degrees():
    # The intersection is a regular octagon whose apothem is half the side a: octagon side a * tan(pi / 8),
    # area 2 (1 + sqrt 2) side^2.
    a = 3.0
    octagon = 2 * (1 + math.sqrt(2)) * (a * math.tan(math.pi / 8)) ** 2
    expected = octagon / (2 * a * a - octagon)
    assert iou1([1.0, -2.0, a, a, 0.0], [1.0, -2.0, a, a, math.pi / 4]) == pytest.approx(expected, abs=1e-12)
    assert expected == pytest.approx(1 / math.sqrt(2), abs=1e-12)      # the same in closed form


def test_half_overlap_containment_and_opposite_headings():
    assert iou1([0.0, 0.0, 2.0, 2.0, 0.0], [1.0, 0.0, 2.0, 2.0, 0.0]) == pytest.approx(1 / 3, abs=1e-12)
    assert iou1([0.0, 0.0, 2.0, 2.0, 0.0], [0.0, 1.0, 2.0, 2.0, 0.0]) == pytest.approx(1 / 3, abs=1e-12)
    # A unit square (circumradius 0.71) inside a 4x2 box (half width 1), at another heading: area ratio 1 / 8.
    assert iou1([0.0, 0.0, 4.0, 2.0, 0.3], [0.1, 0.0, 1.0, 1.0, 0.9]) == pytest.approx(1 / 8, abs=1e-12)
    assert iou1([0.1, 0.0, 1.0, 1.0, 0.9], [0.0, 0.0, 4.0, 2.0, 0.3]) == pytest.approx(1 / 8, abs=1e-12)
    box = [1.0, 2.0, 3.0, 1.5, 0.4]
    for turn in (math.pi, -math.pi, 2 * math.pi, 3 * math.pi):
        assert iou1(box, box[:4] + [box[4] + turn]) == pytest.approx(1.0, abs=1e-12)


def test_zero_area_boxes_give_zero_not_nan():
    a = np.array([[0.0, 0.0, 2.0, 2.0, 0.0], [0.0, 0.0, 0.0, 2.0, 0.0], [0.0, 0.0, 2.0, 0.0, 0.5],
                  [0.0, 0.0, -2.0, -2.0, 0.0], [0.0, 0.0, 0.0, 0.0, 0.0]])
    iou = rotated_iou(a, a)
    assert not np.isnan(iou).any()
    np.testing.assert_array_equal(iou, np.diag([1.0, 0, 0, 0, 0]) * iou[0, 0])
    assert iou[0, 0] == pytest.approx(1.0, abs=1e-12)


def test_shapes_symmetry_and_bad_input():
    rng = np.random.default_rng(1)
    a, b = random_boxes(rng, 7), random_boxes(rng, 11)
    np.testing.assert_allclose(rotated_iou(a, b), rotated_iou(b, a).T, atol=1e-12)
    assert rotated_iou(np.zeros((0, 5)), b).shape == (0, 11)
    assert rotated_iou(a, np.zeros((0, 5))).shape == (7, 0)
    assert rotated_iou(np.zeros((0, 5)), np.zeros((0, 5))).shape == (0, 0)
    assert rotated_iou(a, b).dtype == np.float64
    with pytest.raises(ValueError, match=r"\[N, 5\]"):
        rotated_iou(np.zeros((3, 7)), b)


def shapely_iou(a, b):
    pa, pb = Polygon(bev_box_outline(a)), Polygon(bev_box_outline(b))
    inter = pa.intersection(pb).area
    return inter / (pa.area + pb.area - inter)


def bev_box_outline(box):
    """Corners written out here from the convention, not taken from bev_corners."""
    x, y, l, w, h = box
    front, left = np.array([math.cos(h), math.sin(h)]) * l / 2, np.array([-math.sin(h), math.cos(h)]) * w / 2
    centre = np.array([x, y])
    return [centre + front - left, centre + front + left, centre - front + left, centre - front - left]


def tricky_pairs(rng):
    """Random boxes plus near-degenerate pairs: tiny heading changes, shared edges, nested, translated far away."""
    a, b = random_boxes(rng, 60), random_boxes(rng, 80)
    b[:20] = a[:20] + np.concatenate([rng.normal(0, 1e-6, (20, 2)), np.zeros((20, 2)), rng.normal(0, 1e-7, (20, 1))], 1)
    b[20:30, :4] = a[20:30, :4]
    b[20:30, 4] = a[20:30, 4] + rng.choice([math.pi / 2, math.pi, 1e-9], 10)
    b[30:40, 2:4] = a[30:40, 2:4] * 0.5
    b[30:40, :2], b[30:40, 4] = a[30:40, :2], a[30:40, 4]
    shift = np.array([70.0, -70.0, 0, 0, 0])
    return np.concatenate([a, a[:10] + shift]), np.concatenate([b, b[:10] + shift])


@pytest.mark.skipif(Polygon is None, reason="shapely is not installed (it is in the `test` extra)")
def test_random_boxes_match_shapely():
    a, b = tricky_pairs(np.random.default_rng(2))
    iou = rotated_iou(a, b)
    expected = np.array([[shapely_iou(p, q) for q in b] for p in a])
    assert (expected > 0.05).sum() > 1000         # most pairs overlap: the clipping is what gets checked
    np.testing.assert_allclose(iou, expected, rtol=0, atol=1e-9)


def grid_iou(a, b, step):
    """IoU from the cell centres of a square grid of `step` inside each box, tested in the box's own frame."""
    reach = max(np.hypot(*a[2:4]), np.hypot(*b[2:4])) / 2
    lo = np.minimum(a[:2], b[:2]) - reach
    hi = np.maximum(a[:2], b[:2]) + reach
    xs = np.arange(lo[0] + step / 2, hi[0], step)
    ys = np.arange(lo[1] + step / 2, hi[1], step)
    px, py = np.meshgrid(xs, ys, indexing="ij")

    def inside(box):
        x, y, l, w, h = box
        dx, dy = px - x, py - y
        along, across = dx * math.cos(h) + dy * math.sin(h), -dx * math.sin(h) + dy * math.cos(h)
        return (np.abs(along) <= l / 2) & (np.abs(across) <= w / 2)

    in_a, in_b = inside(a), inside(b)
    return (in_a & in_b).sum() / (in_a | in_b).sum()


def test_random_boxes_match_a_fine_grid():
    # Step 0.02 m: only cells cut by an edge can be miscounted, so the area error is below perimeter x step and
    # shrinks with the step; here it reaches 1.5e-3 in IoU (45-degree edges alias most), so 5e-3 leaves room.
    rng = np.random.default_rng(3)
    a, b = random_boxes(rng, 10, spread=1.5), random_boxes(rng, 10, spread=1.5)
    iou = rotated_iou(a, b)
    expected = np.array([[grid_iou(p, q, 0.02) for q in b] for p in a])
    assert ((expected > 0.05) & (expected < 0.95)).sum() >= 40
    np.testing.assert_allclose(iou, expected, rtol=0, atol=5e-3)


def test_a_wrong_heading_sign_would_be_caught_by_the_grid():
    # The grid check above can fail: mirrored headings move it well past its tolerance.
    a, b = np.array([0.0, 0.0, 4.0, 1.0, 0.5]), np.array([1.0, 0.8, 4.0, 1.0, 0.0])
    mirrored = a * np.array([1, 1, 1, 1, -1])
    assert abs(iou1(mirrored, b) - grid_iou(a, b, 0.02)) > 0.05
