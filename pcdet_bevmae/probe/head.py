"""The probe head: two 3 x 3 convs on the standardized BEV map, and its CenterNet-style loss.

    x = (features - mean) / std        per channel, statistics of the training frames (fixed buffers)
    h = ReLU(conv3x3(C_in -> hidden)(x))
    out = conv3x3(hidden -> num_classes + 2)(h)      heatmap logits, then offset (dx, dy) in cells

Heatmap: penalty-reduced focal loss (alpha 2, beta 4) of sigmoid(logits) against the Gaussian targets, summed
and divided by the number of centers; offset: L1 at the center cells, divided likewise.
"""
import torch
import torch.nn as nn

HEAT_PRIOR = 0.1  # initial heatmap score, so the first steps are not swamped by the many negative cells


class ProbeHead(nn.Module):
    def __init__(self, in_channels, num_classes, hidden=64, predict_offset=True):
        super().__init__()
        self.num_classes = num_classes
        self.predict_offset = predict_offset
        self.register_buffer("mean", torch.zeros(1, in_channels, 1, 1))
        self.register_buffer("std", torch.ones(1, in_channels, 1, 1))
        self.conv1 = nn.Conv2d(in_channels, hidden, 3, padding=1)
        self.conv2 = nn.Conv2d(hidden, num_classes + (2 if predict_offset else 0), 3, padding=1)
        with torch.no_grad():
            self.conv2.bias[:num_classes].fill_(float(torch.logit(torch.tensor(HEAT_PRIOR))))
            self.conv2.bias[num_classes:].fill_(0.5)

    def set_normalization(self, mean, std):
        self.mean.copy_(torch.as_tensor(mean, dtype=torch.float32).view_as(self.mean))
        std = torch.as_tensor(std, dtype=torch.float32).view_as(self.std)
        self.std.copy_(torch.where(std > 1e-6, std, torch.ones_like(std)))

    def forward(self, features):
        x = (features - self.mean) / self.std
        out = self.conv2(torch.relu(self.conv1(x)))
        heat = out[:, :self.num_classes]
        offset = out[:, self.num_classes:] if self.predict_offset else None
        return heat, offset


def focal_loss(logits, target, num_pos, alpha=2.0, beta=4.0):
    """Penalty-reduced pixel focal loss (CornerNet / CenterNet) summed over cells, divided by max(num_pos, 1)."""
    prob = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    pos = target.eq(1).float()
    neg = 1.0 - pos
    pos_term = -torch.log(prob) * (1 - prob) ** alpha * pos
    neg_term = -torch.log(1 - prob) * prob ** alpha * (1 - target) ** beta * neg
    return (pos_term.sum() + neg_term.sum()) / max(float(num_pos), 1.0)


def offset_loss(offset, centers, targets, num_pos):
    """L1 between the predicted offset at each center cell and its target. `centers` [K, 4]: batch, class, row,
    column; `targets` [K, 2]."""
    if offset is None or len(centers) == 0:
        return offset.sum() * 0.0 if offset is not None else torch.zeros(())
    b, _, rows, cols = centers.unbind(1)
    pred = offset[b, :, rows, cols]  # [K, 2]
    return (pred - targets).abs().sum() / max(float(num_pos), 1.0)
