"""The probe head: two 3 x 3 convs on the standardized BEV map, and its CenterNet-style loss.

    x = (features - mean) / std        per channel, statistics of the training frames (fixed buffers)
    h = ReLU(conv3x3(C_in -> hidden)(x))
    out = conv3x3(hidden -> num_classes + 2 [+ 6])(h)    heatmap logits, offset (dx, dy) in cells, and with
                                                         predict_box CenterPoint's box code (targets.py)

Heatmap: penalty-reduced focal loss (alpha 2, beta 4) of sigmoid(logits) against the Gaussian targets, summed
and divided by the number of centers; offset and box code: L1 at the center cells, divided likewise (weight 1
each, as CenterPoint's code weights).
"""
import numpy as np
import torch
import torch.nn as nn

from .targets import BOX_CODE_SIZE

HEAT_PRIOR = 0.1  # initial heatmap score, so the first steps are not swamped by the many negative cells


class ProbeHead(nn.Module):
    def __init__(self, in_channels, num_classes, hidden=64, predict_offset=True, predict_box=False):
        super().__init__()
        self.num_classes = num_classes
        self.predict_offset = predict_offset
        self.predict_box = predict_box
        self.register_buffer("mean", torch.zeros(1, in_channels, 1, 1))
        self.register_buffer("std", torch.ones(1, in_channels, 1, 1))
        self.conv1 = nn.Conv2d(in_channels, hidden, 3, padding=1)
        extra = (2 if predict_offset else 0) + (BOX_CODE_SIZE if predict_box else 0)
        self.conv2 = nn.Conv2d(hidden, num_classes + extra, 3, padding=1)
        with torch.no_grad():
            self.conv2.bias[:num_classes].fill_(float(torch.logit(torch.tensor(HEAT_PRIOR))))
            self.conv2.bias[num_classes:].fill_(0.5)  # the offset at the cell's centre
            if predict_box:
                self.conv2.bias[num_classes + extra - BOX_CODE_SIZE:].zero_()

    def set_normalization(self, mean, std):
        self.mean.copy_(torch.as_tensor(mean, dtype=torch.float32).view_as(self.mean))
        std = torch.as_tensor(std, dtype=torch.float32).view_as(self.std)
        self.std.copy_(torch.where(std > 1e-6, std, torch.ones_like(std)))

    def forward(self, features):
        x = (features - self.mean) / self.std
        out = self.conv2(torch.relu(self.conv1(x)))
        heat = out[:, :self.num_classes]
        k = self.num_classes + (2 if self.predict_offset else 0)
        offset = out[:, self.num_classes:k] if self.predict_offset else None
        box = out[:, k:] if self.predict_box else None
        return heat, offset, box


def focal_loss(logits, target, num_pos, alpha=2.0, beta=4.0):
    """Penalty-reduced pixel focal loss (CornerNet / CenterNet) summed over cells, divided by max(num_pos, 1)."""
    prob = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    pos = target.eq(1).float()
    neg = 1.0 - pos
    pos_term = -torch.log(prob) * (1 - prob) ** alpha * pos
    neg_term = -torch.log(1 - prob) * prob ** alpha * (1 - target) ** beta * neg
    return (pos_term.sum() + neg_term.sum()) / max(float(num_pos), 1.0)


def center_l1_loss(maps, centers, targets, num_pos):
    """L1 between the regression maps [B, D, H, W] read at each center cell and its targets [K, D], summed and
    divided by max(num_pos, 1). `centers` [K, 4]: batch, class, row, column."""
    if maps is None:
        return torch.zeros(())
    if len(centers) == 0:
        return maps.sum() * 0.0
    b, _, rows, cols = centers.unbind(1)
    pred = maps[b, :, rows, cols]  # [K, D]
    return (pred - targets).abs().sum() / max(float(num_pos), 1.0)


def probe_loss(head_out, heat, centers, offsets, box_targets):
    """Focal loss + L1 offset + L1 box code of one batch. `head_out` the head's (logits, offset, box); `heat`
    [B, C, H, W]; `centers` [K, 4]; `offsets` [K, 2]; `box_targets` [K, 6]."""
    logits, offset, box = head_out
    num_pos = len(centers)
    loss = focal_loss(logits, heat, num_pos)
    if offset is not None:
        loss = loss + center_l1_loss(offset, centers, offsets, num_pos)
    if box is not None:
        loss = loss + center_l1_loss(box, centers, box_targets, num_pos)
    return loss


def batch_targets(targets, idx):
    """probe_loss's targets of the frames at positions `idx` of `targets`, in batch order: (heatmaps [B, C, H, W];
    centers [K, 4] batch, class, row, column; offsets [K, 2]; box targets [K, 6])."""
    heat = torch.from_numpy(np.stack([targets[i].heatmap for i in idx]))
    centers = [np.column_stack([np.full(len(targets[i].centers), b), targets[i].centers]) for b, i in enumerate(idx)]
    centers = torch.from_numpy(np.concatenate(centers).astype(np.int64)).reshape(-1, 4)
    offsets = torch.from_numpy(np.concatenate([targets[i].offsets for i in idx])).reshape(-1, 2)
    boxes = torch.from_numpy(np.concatenate([targets[i].box_targets for i in idx])).reshape(-1, BOX_CODE_SIZE)
    return heat, centers, offsets, boxes
