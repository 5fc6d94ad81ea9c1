"""A bird's-eye view of one frame under a pre-trained BEV-MAE (or VoxelMAE) model: what was masked, and for the
masked part the predicted points against the true ones, drawn with matplotlib (the `viz` extra).

    python tools/visualize.py --ckpt CKPT --cfg_file CFG --frame FILE --out bev.png [--inches 8] [--dpi 120]

The frame (`.npy` / `.bin`, the config's src_feature_list columns) goes through the config's pipeline without
augmentation; the mask is drawn with `--seed` (as the dataset would for sample 0 of epoch 0). The picture, in
metres, north up: light grey visible cells, light orange masked cells, dark grey points of visible cells, blue
true points and red predicted points of the masked cells, with a legend of the counts. (VoxelMAE: columns of
fine voxels instead of cells.) Below it a side view, z against x, of the strip of cells (dashed above) whose
masked cells hold the most points: its visible points, and the masked cells' true and predicted points. Training writes the same picture to TensorBoard (OPTIMIZATION.BEV_PICTURE_INTERVAL).
"""
import argparse
import sys
from pathlib import Path

try:
    import pcdet_bevmae  # noqa: F401
except ImportError:  # run from a checkout without `pip install -e .`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pcdet_bevmae.version import add_version_flag  # noqa: E402


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_version_flag(parser)
    parser.add_argument("--ckpt", required=True, help="a checkpoint of tools/train.py (model_state)")
    parser.add_argument("--cfg_file", required=True)
    parser.add_argument("--frame", required=True, help="one scan, .npy or .bin")
    parser.add_argument("--out", default="bev.png")
    parser.add_argument("--inches", type=float, default=8.0, help="width of the picture in inches (the BEV is "
                                                                   "square, the side view below adds 40 %%)")
    parser.add_argument("--dpi", type=int, default=120, help="pixels per inch (8 x 120: 960 x 1344 px)")
    parser.add_argument("--seed", type=int, default=0, help="mask seed")
    parser.add_argument("--set", dest="set_cfgs", nargs=argparse.REMAINDER, default=None)
    args = parser.parse_args(argv)
    if args.inches <= 0 or args.dpi <= 0:
        parser.error(f"--inches {args.inches} --dpi {args.dpi}: both must be positive")
    return args


def _one_frame_dataset(cfg, frame, seed):
    from pcdet_bevmae.datasets.dataset import PretrainDataset
    from pcdet_bevmae.datasets.io import load_scan

    class OneFrame(PretrainDataset):
        def __len__(self):
            return 1

        def get_sample(self, index, context=None):
            columns = len(self.dataset_cfg.POINT_FEATURE_ENCODING.src_feature_list)
            return {"points": load_scan(frame, columns), "frame_id": Path(frame).name}

    cfg.DATA_CONFIG.SEED = seed
    return OneFrame(cfg.DATA_CONFIG, cfg.CLASS_NAMES, training=False, root_path=".")


def main(argv=None):
    import torch

    from pcdet_bevmae.datasets.dataset import collate_batch
    from pcdet_bevmae.checkpoints.files import load_checkpoint, load_model_state
    from pcdet_bevmae.engine.trainer import load_data_to_device
    from pcdet_bevmae.models import build_network
    from pcdet_bevmae.schema import load_config_or_exit
    from pcdet_bevmae.viz.bev_picture import (MASKED, VISIBLE, MissingVizExtra, bev_layers, draw_bev,
                                             require_matplotlib, save_png)

    args = parse_args(argv)
    try:
        require_matplotlib()
    except MissingVizExtra as err:
        raise SystemExit(f"tools/visualize.py: {err}")
    cfg = load_config_or_exit(args.cfg_file, args.set_cfgs)
    dataset = _one_frame_dataset(cfg, args.frame, args.seed)
    batch = collate_batch([dataset[(0, 0)]])
    model = build_network(cfg.MODEL, num_class=len(cfg.CLASS_NAMES), dataset=dataset)
    load_model_state(model, load_checkpoint(args.ckpt)["model_state"], strict=True)
    model.eval()
    with torch.no_grad():
        preds, _ = model(load_data_to_device(batch, "cpu"))
    layers = bev_layers(cfg, {**batch, **preds}, index=0)
    fig = draw_bev(layers, title=f"{Path(args.frame).name} under {Path(args.ckpt).name}", inches=args.inches,
                   dpi=args.dpi)
    save_png(fig, args.out)
    width, height = (int(round(v)) for v in fig.get_size_inches() * fig.dpi)
    classes = layers["classes"]
    summary = {"masked": int((classes == MASKED).sum()), "visible": int((classes == VISIBLE).sum()),
               "true_points": len(layers["true_points"]), "pred_points": len(layers["pred_points"])}
    print(f"{args.out}: {width} x {height} px; {summary['masked']} masked and {summary['visible']} visible "
          f"{layers['units']}; {summary['true_points']} true (blue) and {summary['pred_points']} predicted (red) "
          "points")
    return summary


if __name__ == "__main__":
    import warnings

    warnings.filterwarnings("ignore", category=UserWarning, module="spconv")
    main()
