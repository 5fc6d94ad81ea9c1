"""Center-distance average precision of predicted heatmap peaks.

Decoding: per class, a cell is a peak when it is the maximum of its 3 x 3 neighbourhood (local-max NMS) and
scores above 0; the `top_k` highest peaks of each class are kept, placed at cell + predicted offset (the cell's
center without an offset head).

Matching (per class, over all evaluated frames at once, as nuScenes' center-distance AP does): predictions are
taken in decreasing score; each is a true positive when the nearest true center of its frame not yet matched lies
within the threshold (distance <= threshold, in metres, in the BEV plane), which it then claims; otherwise a false
positive. AP is the area under the precision-recall curve with precision made monotone (at each recall, the best
precision at that recall or beyond), summed over the recall steps of the true positives:

    AP = sum over true positives i (in score order) of (1 / num_gt) * max_{j >= rank(i)} precision_j

A class with no true center in the evaluated frames has no AP (NaN) and is left out of the mean.

Box AP (with the head's box code): the same matching and AP, a prediction claiming the unclaimed true box of its
frame and class with the highest BEV rotated IoU when that IoU reaches the class's threshold: 0.5 for vehicles,
0.3 for the small classes (pedestrians, cyclists, cones...). Those are the thresholds of BEV detection benchmarks'
lenient setting (nuScenes-style small-object leniency, KITTI's "easy" IoU for small classes); KITTI's 0.7 / 0.5
asks for sub-decimetre centres, which a head on 0.8-1.6 m cells rarely gives, so both inits would sit near 0 and
the comparison would say nothing. `box_map` is the mean of the box APs over classes with true boxes.
"""
import numpy as np
import torch
import torch.nn.functional as F

from .box_iou import rotated_iou
from .targets import decode_box_code

THRESHOLDS = (1.0, 2.0)
VEHICLE_IOU, SMALL_IOU = 0.5, 0.3
SMALL_CLASSES = {"pedestrian", "cyclist", "bicycle", "motorcycle", "traffic_cone", "barrier", "sign"}


def iou_threshold(class_name):
    """The box AP's IoU threshold of a class: SMALL_IOU for the small classes, VEHICLE_IOU otherwise."""
    return SMALL_IOU if str(class_name).lower() in SMALL_CLASSES else VEHICLE_IOU


def decode_peaks(heatmap, grid, offset=None, top_k=50, kernel=3, min_score=0.0, box=None):
    """Peaks of one frame: per class (scores [P], xy [P, 2]), or with `box` [6, H, W] (the box code)
    (scores [P], xy [P, 2], boxes [P, 7]). `heatmap` [C, H, W] scores (after the sigmoid); `offset` [2, H, W]
    sub-cell (dx, dy) in cells or None. Peaks scoring `min_score` or less are dropped."""
    heat = torch.as_tensor(heatmap, dtype=torch.float32)
    pooled = F.max_pool2d(heat[None], kernel, stride=1, padding=kernel // 2)[0]
    keep = (heat == pooled) & (heat > min_score)
    out = []
    for c in range(heat.shape[0]):
        rows, cols = torch.nonzero(keep[c], as_tuple=True)
        scores = heat[c, rows, cols]
        order = torch.argsort(scores, descending=True, stable=True)[:top_k]
        rows, cols, scores = rows[order], cols[order], scores[order]
        if offset is not None:
            off = torch.as_tensor(offset, dtype=torch.float32)
            fx, fy = cols.double() + off[0, rows, cols].double(), rows.double() + off[1, rows, cols].double()
        else:
            fx, fy = cols.double() + 0.5, rows.double() + 0.5
        x, y = grid.to_metric(fx.numpy(), fy.numpy())
        xy = np.stack([x, y], axis=-1).reshape(-1, 2)
        scores = scores.numpy().astype(np.float64)
        if box is None:
            out.append((scores, xy))
            continue
        code = torch.as_tensor(box, dtype=torch.float32)[:, rows, cols].T.double().numpy()
        z, sizes, heading = decode_box_code(code)
        out.append((scores, xy, np.column_stack([xy, z, sizes, heading]).reshape(-1, 7)))
    return out


def average_precision(predictions, truths, threshold):
    """Center-distance AP of one class. `predictions`: per frame (scores [P], xy [P, 2], ...); `truths`: per
    frame [G, >= 2] (x, y first)."""
    def affinity(f, pred, gt):
        xy = np.asarray(pred[1], dtype=np.float64).reshape(-1, 2)
        return -np.linalg.norm(xy[:, None, :] - gt[None, :, :2], axis=2)
    return _average_precision(predictions, truths, affinity, -threshold)


def box_average_precision(predictions, truths, threshold):
    """Rotated-IoU AP of one class. `predictions`: per frame (scores [P], xy [P, 2], boxes [P, 7]); `truths`: per
    frame boxes [G, 7] (x, y, z, l, w, h, heading)."""
    def affinity(f, pred, gt):
        return rotated_iou(pred[2][:, [0, 1, 3, 4, 6]], gt[:, [0, 1, 3, 4, 6]])
    return _average_precision(predictions, truths, affinity, threshold)


def _average_precision(predictions, truths, affinity, minimum):
    """AP of one class: predictions taken in decreasing score; each claims the unclaimed truth of its frame with
    the highest affinity (affinity(frame, prediction tuple, truths) -> [P, G]) when it is >= `minimum`."""
    num_gt = sum(len(t) for t in truths)
    if num_gt == 0:
        return float("nan")
    entries = [(float(s), f, p) for f, pred in enumerate(predictions) for p, s in enumerate(pred[0])]
    entries.sort(key=lambda e: -e[0])  # stable: ties keep frame, then peak order
    claimed = [np.zeros(len(t), dtype=bool) for t in truths]
    scores = [affinity(f, pred, np.asarray(truths[f], dtype=np.float64).reshape(len(truths[f]), -1))
              if len(pred[0]) and len(truths[f]) else None for f, pred in enumerate(predictions)]
    hits = np.zeros(len(entries), dtype=bool)
    for i, (_, f, p) in enumerate(entries):
        if scores[f] is None:
            continue
        row = np.where(claimed[f], -np.inf, scores[f][p])
        j = int(np.argmax(row))
        if row[j] >= minimum:
            claimed[f][j] = True
            hits[i] = True
    if not hits.any():
        return 0.0
    tp = np.cumsum(hits)
    precision = tp / np.arange(1, len(hits) + 1)
    best_beyond = np.maximum.accumulate(precision[::-1])[::-1]
    return float(best_beyond[hits].sum() / num_gt)


def evaluate(predictions, truths, class_names, thresholds=THRESHOLDS):
    """`predictions`: per frame, per class (scores, xy) or (scores, xy, boxes); `truths`: per frame, per class
    [G, 2] centres or [G, 7] boxes.

    Returns {"ap": {class: {threshold: AP}}, "mean": {threshold: mAP}, "probe_map": mean over thresholds,
    "num_gt": {class: count}}, and with predicted and true boxes also "box_ap": {class: AP}, "box_iou": {class:
    threshold}, "box_map"; means skip the classes without true centers."""
    ap, box_ap, num_gt = {}, {}, {}
    with_boxes = all(len(frame[c]) == 3 for frame in predictions for c in range(len(class_names))) and all(
        np.asarray(frame[c]).reshape(len(frame[c]), -1).shape[1] >= 7 for frame in truths
        for c in range(len(class_names)) if len(frame[c]))
    for c, name in enumerate(class_names):
        preds_c = [frame[c] for frame in predictions]
        truths_c = [frame[c] for frame in truths]
        num_gt[name] = int(sum(len(t) for t in truths_c))
        ap[name] = {t: average_precision(preds_c, truths_c, t) for t in thresholds}
        if with_boxes:
            box_ap[name] = box_average_precision(preds_c, truths_c, iou_threshold(name))
    present = [name for name in class_names if num_gt[name] > 0]
    mean = {t: float(np.mean([ap[name][t] for name in present])) if present else float("nan") for t in thresholds}
    out = {"ap": ap, "mean": mean, "probe_map": float(np.mean([mean[t] for t in thresholds])), "num_gt": num_gt}
    if with_boxes:
        out.update(box_ap=box_ap, box_iou={name: iou_threshold(name) for name in class_names},
                   box_map=float(np.mean([box_ap[name] for name in present])) if present else float("nan"),
                   box_errors={name: box_errors([f[c] for f in predictions], [f[c] for f in truths])
                               for c, name in enumerate(class_names)})
    return out


def box_errors(predictions, truths, within=1.0):
    """Where box AP is lost, for one class: each true box is paired with the nearest predicted centre of its frame
    (any score). Returns the number of true boxes and of those with a prediction within `within` metres, and over
    those, the medians of the heading error modulo 180 degrees (a half-turned box is the same box; 0-90), of the
    length and width errors (predicted - true, metres) and of the BEV IoU."""
    heading, length, width, iou = [], [], [], []
    for pred, gt in zip(predictions, truths):
        if not len(gt) or not len(pred[0]):
            continue
        gt = np.asarray(gt, dtype=np.float64).reshape(len(gt), -1)
        boxes = np.asarray(pred[2], dtype=np.float64).reshape(-1, 7)
        dist = np.linalg.norm(boxes[:, None, :2] - gt[None, :, :2], axis=2)
        for g, p in enumerate(np.argmin(dist, axis=0)):
            if dist[p, g] > within:
                continue
            turn = abs(boxes[p, 6] - gt[g, 6]) % np.pi
            heading.append(np.degrees(min(turn, np.pi - turn)))
            length.append(boxes[p, 3] - gt[g, 3])
            width.append(boxes[p, 4] - gt[g, 4])
            iou.append(rotated_iou(boxes[p:p + 1, [0, 1, 3, 4, 6]], gt[g:g + 1, [0, 1, 3, 4, 6]])[0, 0])
    def median(v):
        return float(np.median(v)) if v else float("nan")
    return {"true": int(sum(len(t) for t in truths)), "within": len(heading), "heading_deg": median(heading),
            "length_m": median(length), "width_m": median(width), "iou": median(iou)}
