"""A bird's-eye view of one frame under a pre-trained BEV-MAE (or VoxelMAE) model: what was masked, and for the
masked part the predicted points against the true ones.

    python tools/visualize.py --ckpt CKPT --cfg_file CFG --frame FILE --out bev.png [--scale 8] [--seed 0]

The frame (`.npy` / `.bin`, the config's src_feature_list columns) goes through the config's pipeline without
augmentation; the mask is drawn with `--seed` (as the dataset would for sample 0 of epoch 0). Picture, north up:
    white: empty cells     light grey: visible cells     light orange: masked cells
    dark grey: points of visible cells     red: predicted points     blue: true points of masked cells (on top)
(VoxelMAE: the footprints of visible and masked voxels instead of cells.) The PNG is written by a small numpy
rasterizer and zlib, so no plotting library is needed.
"""
import argparse
import struct
import sys
import zlib
from pathlib import Path

import numpy as np

try:
    import pcdet_bevmae  # noqa: F401
except ImportError:  # run from a checkout without `pip install -e .`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

COLOURS = {
    "empty": (255, 255, 255),
    "visible": (215, 215, 215),
    "masked": (255, 214, 160),
    "visible_points": (90, 90, 90),
    "true_points": (30, 90, 230),
    "pred_points": (225, 30, 30),
}


def write_png(path, rgb):
    """uint8 [H, W, 3] → an 8-bit truecolour PNG (filter 0 on every row)."""
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    height, width, _ = rgb.shape
    raw = np.concatenate([np.zeros((height, 1), np.uint8), rgb.reshape(height, width * 3)], axis=1).tobytes()

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    png = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b"")
    Path(path).write_bytes(png)


class Canvas:
    """Metric BEV canvas over the point-cloud range: x to the right, y up; `pixel` metres per pixel."""

    def __init__(self, point_cloud_range, pixel):
        self.x0, self.y0 = float(point_cloud_range[0]), float(point_cloud_range[1])
        self.pixel = float(pixel)
        self.width = int(round((point_cloud_range[3] - self.x0) / pixel))
        self.height = int(round((point_cloud_range[4] - self.y0) / pixel))
        self.image = np.empty((self.height, self.width, 3), np.uint8)
        self.image[:] = COLOURS["empty"]

    def paint_grid(self, classes, cell):
        """`classes` [H_g, W_g] int (0 empty, 1 visible, 2 masked) of a grid of `cell` (dx, dy) metres. Cells
        larger than a pixel are sampled at pixel centres; smaller ones are pooled (a pixel shows the highest class
        of the cells in it, so a masked voxel is never hidden by a visible neighbour)."""
        if cell[0] >= self.pixel:
            cols = np.minimum(((np.arange(self.width) + 0.5) * self.pixel / cell[0]).astype(np.int64),
                              classes.shape[1] - 1)
            rows = np.minimum(((np.arange(self.height) + 0.5) * self.pixel / cell[1]).astype(np.int64),
                              classes.shape[0] - 1)
            sampled = classes[rows[:, None], cols[None, :]]
        else:
            gy, gx = np.nonzero(classes)
            sampled = np.zeros((self.height, self.width), dtype=classes.dtype)
            r = np.minimum(((gy + 0.5) * cell[1] / self.pixel).astype(np.int64), self.height - 1)
            c = np.minimum(((gx + 0.5) * cell[0] / self.pixel).astype(np.int64), self.width - 1)
            np.maximum.at(sampled, (r, c), classes[gy, gx])
        sampled = sampled[::-1]                                          # north up
        for value, name in ((1, "visible"), (2, "masked")):
            self.image[sampled == value] = COLOURS[name]

    def dots(self, xy, colour, radius=0):
        if len(xy) == 0:
            return
        c = np.floor((xy[:, 0] - self.x0) / self.pixel).astype(np.int64)
        r = self.height - 1 - np.floor((xy[:, 1] - self.y0) / self.pixel).astype(np.int64)
        for dr in range(-radius, radius + 1):
            for dc in range(-radius, radius + 1):
                rr, cc = r + dr, c + dc
                keep = (rr >= 0) & (rr < self.height) & (cc >= 0) & (cc < self.width)
                self.image[rr[keep], cc[keep]] = colour


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--ckpt", required=True, help="a checkpoint of tools/train.py (model_state)")
    parser.add_argument("--cfg_file", required=True)
    parser.add_argument("--frame", required=True, help="one scan, .npy or .bin")
    parser.add_argument("--out", default="bev.png")
    parser.add_argument("--scale", type=int, default=8,
                        help="pixels per side of a BEV cell (VoxelMAE: of 8 voxels)")
    parser.add_argument("--seed", type=int, default=0, help="mask seed")
    parser.add_argument("--set", dest="set_cfgs", nargs=argparse.REMAINDER, default=None)
    return parser.parse_args(argv)


def _one_frame_dataset(cfg, frame, seed):
    from pcdet_bevmae.datasets.dataset import PretrainDataset
    from pcdet_bevmae.datasets.io import load_scan

    class OneFrame(PretrainDataset):
        def __len__(self):
            return 1

        def get_sample(self, index):
            columns = len(self.dataset_cfg.POINT_FEATURE_ENCODING.src_feature_list)
            return {"points": load_scan(frame, columns), "frame_id": Path(frame).name}

    cfg.DATA_CONFIG.SEED = seed
    return OneFrame(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=False, root_path=".")


def render(cfg, sample, preds, scale=4):
    """The picture (uint8 [H, W, 3]) and a summary dict, from one processed sample and the model's outputs."""
    data = cfg.DATA_CONFIG
    pcr = np.asarray(data.POINT_CLOUD_RANGE, dtype=np.float64)
    steps = {s.NAME: s for s in data.DATA_PROCESSOR}
    vsize = np.asarray(steps["transform_points_to_voxels"].VOXEL_SIZE, dtype=np.float64)
    grid = np.round((pcr[3:6] - pcr[:3]) / vsize).astype(np.int64)
    points = np.asarray(sample["points"])[:, :3].astype(np.float64)
    voxel_model = cfg.MODEL.NAME == "VoxelMAE"
    if voxel_model:
        step = steps["voxel_mae_masking"]
        unit = vsize[:2]
        shape = (int(grid[1]), int(grid[0]))
        masked_units = np.asarray(sample["voxel_mask_coords"])[:, 1:3].astype(np.int64)     # (y, x)
        visible_units = np.asarray(sample["voxel_coords"])[:, 1:3].astype(np.int64)
        centres = pcr[:3] + (np.asarray(sample["voxel_mask_coords"])[:, ::-1] + 0.5) * vsize
        scale_xyz = vsize
        gt, gt_row = sample["voxel_mask_points"], sample["voxel_mask_point_voxel"]
        pred = preds.get("voxelmae_pred_points")
        pixel = vsize[0] * 8 / scale
    else:
        step = steps["bev_mae_masking"]
        stride = int(step.get("BEV_STRIDE", 8))
        unit = vsize[:2] * stride
        shape = (-(-int(grid[1]) // stride), -(-int(grid[0]) // stride))
        masked_units = np.asarray(sample["bev_mask_cells"]).astype(np.int64)                 # (y, x)
        coords = np.asarray(sample["voxel_coords"]).astype(np.int64)
        visible_units = coords[:, 1:3] // stride
        cells = masked_units[:, ::-1].astype(np.float64)                                     # (x, y)
        centres = np.column_stack([pcr[:2] + (cells + 0.5) * unit, np.full(len(cells), (pcr[2] + pcr[5]) / 2)])
        scale_xyz = np.array([unit[0], unit[1], pcr[5] - pcr[2]])
        gt, gt_row = sample["bev_mask_points"], sample["bev_mask_point_cell"]
        pred = preds.get("bevmae_pred_points")
        pixel = unit[0] / scale
    if step.get("COORD_TARGET", "normalized") == "absolute":
        scale_xyz = np.ones(3)
    classes = np.zeros(shape, dtype=np.int8)
    classes[visible_units[:, 0], visible_units[:, 1]] = 1
    classes[masked_units[:, 0], masked_units[:, 1]] = 2

    canvas = Canvas(pcr, pixel)
    canvas.paint_grid(classes, unit)
    # points of the visible part: those whose unit is not masked
    point_idx = np.floor((points - pcr[:3]) / vsize).astype(np.int64)
    if not voxel_model:
        point_idx[:, :2] //= stride
    inside = np.all((point_idx[:, :2] >= 0) & (point_idx[:, :2] < np.array(shape[::-1])), axis=1)
    visible_pts = points[inside][classes[point_idx[inside, 1], point_idx[inside, 0]] != 2]
    canvas.dots(visible_pts, COLOURS["visible_points"])
    gt = np.asarray(gt, dtype=np.float64)
    gt_row = np.asarray(gt_row, dtype=np.int64)
    true_xyz = centres[gt_row] + gt * scale_xyz
    summary = {"masked": int(len(masked_units)), "visible": int((classes == 1).sum()),
               "true_points": int(len(true_xyz)), "pred_points": 0}
    if pred is not None:  # predictions as 3 x 3 squares (1 px when a unit is under 8 px), true points on top
        pred = np.asarray(pred, dtype=np.float64)
        pred_xyz = (centres[:, None, :] + pred * scale_xyz).reshape(-1, 3)
        canvas.dots(pred_xyz, COLOURS["pred_points"], radius=1 if unit[0] / pixel >= 8 else 0)
        summary["pred_points"] = int(len(pred_xyz))
    canvas.dots(true_xyz, COLOURS["true_points"])
    return canvas.image, summary


def main(argv=None):
    import torch

    from pcdet_bevmae.config import cfg_from_list, cfg_from_yaml_file
    from pcdet_bevmae.datasets.dataset import collate_batch
    from pcdet_bevmae.engine.checkpoint import load_checkpoint, load_model_state
    from pcdet_bevmae.engine.trainer import load_data_to_device
    from pcdet_bevmae.models import build_network
    from pcdet_bevmae.schema import validate_config

    args = parse_args(argv)
    cfg = cfg_from_yaml_file(args.cfg_file)
    if args.set_cfgs:
        cfg_from_list(args.set_cfgs, cfg)
    validate_config(cfg)
    dataset = _one_frame_dataset(cfg, args.frame, args.seed)
    sample = dataset[(0, 0)]
    model = build_network(cfg.MODEL, num_class=len(cfg.CLASS_NAMES), dataset=dataset)
    load_model_state(model, load_checkpoint(args.ckpt)["model_state"], strict=True)
    model.eval()
    with torch.no_grad():
        preds, _ = model(load_data_to_device(collate_batch([sample]), "cpu"))
    preds = {k: v.cpu().numpy() for k, v in preds.items()}
    image, summary = render(cfg, sample, preds, scale=args.scale)
    write_png(args.out, image)
    print(f"{args.out}: {image.shape[1]} x {image.shape[0]} px; {summary['masked']} masked and "
          f"{summary['visible']} visible {'voxel columns' if cfg.MODEL.NAME == 'VoxelMAE' else 'cells'}; "
          f"{summary['true_points']} true (blue) and {summary['pred_points']} predicted (red) points")
    return summary


if __name__ == "__main__":
    import warnings

    warnings.filterwarnings("ignore", category=UserWarning, module="spconv")
    main()
