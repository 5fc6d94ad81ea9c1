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
"""
import numpy as np
import torch
import torch.nn.functional as F

THRESHOLDS = (1.0, 2.0)


def decode_peaks(heatmap, grid, offset=None, top_k=50, kernel=3, min_score=0.0):
    """Peaks of one frame: per class (scores [P], xy [P, 2]). `heatmap` [C, H, W] scores (after the sigmoid);
    `offset` [2, H, W] sub-cell (dx, dy) in cells or None. Peaks scoring `min_score` or less are dropped."""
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
        out.append((scores.numpy().astype(np.float64), np.stack([x, y], axis=-1).reshape(-1, 2)))
    return out


def average_precision(predictions, truths, threshold):
    """AP of one class. `predictions`: per frame (scores [P], xy [P, 2]); `truths`: per frame xy [G, 2]."""
    num_gt = sum(len(t) for t in truths)
    if num_gt == 0:
        return float("nan")
    entries = [(float(s), f, p) for f, (scores, _) in enumerate(predictions) for p, s in enumerate(scores)]
    entries.sort(key=lambda e: -e[0])  # stable: ties keep frame, then peak order
    claimed = [np.zeros(len(t), dtype=bool) for t in truths]
    hits = np.zeros(len(entries), dtype=bool)
    for i, (_, f, p) in enumerate(entries):
        gt = np.asarray(truths[f], dtype=np.float64).reshape(-1, 2)
        if len(gt) == 0:
            continue
        dist = np.linalg.norm(gt - np.asarray(predictions[f][1][p], dtype=np.float64), axis=1)
        dist[claimed[f]] = np.inf
        j = int(np.argmin(dist))
        if dist[j] <= threshold:
            claimed[f][j] = True
            hits[i] = True
    if not hits.any():
        return 0.0
    tp = np.cumsum(hits)
    precision = tp / np.arange(1, len(hits) + 1)
    best_beyond = np.maximum.accumulate(precision[::-1])[::-1]
    return float(best_beyond[hits].sum() / num_gt)


def evaluate(predictions, truths, class_names, thresholds=THRESHOLDS):
    """`predictions`: per frame, per class (scores, xy); `truths`: per frame, per class xy [G, 2].

    Returns {"ap": {class: {threshold: AP}}, "mean": {threshold: mAP}, "probe_map": mean over thresholds,
    "num_gt": {class: count}}; means skip the classes without true centers."""
    ap, num_gt = {}, {}
    for c, name in enumerate(class_names):
        preds_c = [frame[c] for frame in predictions]
        truths_c = [frame[c] for frame in truths]
        num_gt[name] = int(sum(len(t) for t in truths_c))
        ap[name] = {t: average_precision(preds_c, truths_c, t) for t in thresholds}
    mean = {}
    for t in thresholds:
        values = [ap[name][t] for name in class_names if num_gt[name] > 0]
        mean[t] = float(np.mean(values)) if values else float("nan")
    return {"ap": ap, "mean": mean, "probe_map": float(np.mean([mean[t] for t in thresholds])), "num_gt": num_gt}
