"""A backbone-only checkpoint from a BEV-MAE (or any OpenPCDet) checkpoint, for `--pretrained_model`.

    python tools/export_pretrained.py --ckpt output/.../checkpoint_epoch_20.pth --out bevmae_backbone.pth
    python tools/export_pretrained.py --ckpt CKPT --out xyz.pth --keep_features x,y,z          # cross-dataset
    python tools/export_pretrained.py --ckpt CKPT --out nus4.pth --keep_features x,y,z,intensity
    python tools/export_pretrained.py --ckpt CKPT4 --out waymo5.pth --keep_features x,y,z,intensity,elongation \
        --zero_new_features                       # a 4-feature checkpoint for a 5-feature detector

The output holds `model_state` with the `backbone_3d.*` weights only (no decoder, point token or global_step),
`version` (the source's), `used_feature_list` (the first layer's input channels, when known), `config` (the
source's pre-training config, when stored), `encoder_class` and `package_version`. With --keep_features the
first layer's input channels (the last dim of backbone_3d.conv_input.0.weight [16,3,3,3,C]) are kept by name,
in OpenPCDet's order (x, y, z, then the others as listed); the names of the checkpoint's channels come from
--feature_list, --pretrain_cfg, or the checkpoint (its used_feature_list, stored by tools/train.py and by this
tool). For a checkpoint that stores none (an older one, or OpenPCDet's / the official BEV-MAE release) they are
guessed from the first layer's width (5: Waymo's x, y, z, intensity, elongation), and the output says so. A feature the checkpoint was not pre-trained on (e.g. elongation, after pre-training on a folder of x, y, z,
intensity scans) is refused unless --zero_new_features gives it zero weights: the first layer then computes exactly
what it learnt, and fine-tuning trains the new channel.
The file is written atomically.
"""
import argparse
import sys
import warnings
from pathlib import Path

try:
    import pcdet_bevmae  # noqa: F401
except ImportError:  # run from a checkout without `pip install -e .`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pcdet_bevmae.version import add_version_flag  # noqa: E402

from pcdet_bevmae.checkpoints.files import CheckpointError
from pcdet_bevmae.schema import parse_names
from pcdet_bevmae.transfer import TransferError, export_backbone


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_version_flag(parser)
    parser.add_argument("--ckpt", required=True, help="checkpoint to export from")
    parser.add_argument("--out", required=True, help="output .pth")
    parser.add_argument("--keep_features", default=None,
                        help="comma-separated point features the detector feeds, e.g. x,y,z or x,y,z,intensity")
    parser.add_argument("--zero_new_features", action="store_true",
                        help="give the --keep_features that the checkpoint lacks zero-initialised first-layer weights")
    parser.add_argument("--feature_list", default=None,
                        help="comma-separated names of the checkpoint's input features (its used_feature_list)")
    parser.add_argument("--pretrain_cfg", default=None, help="the pre-training config (for its used_feature_list)")
    return parser.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    try:
        export_backbone(args.ckpt, args.out,
                        keep_features=parse_names(args.keep_features) if args.keep_features else None,
                        feature_list=parse_names(args.feature_list) if args.feature_list else None,
                        pretrain_cfg=args.pretrain_cfg, zero_new_features=args.zero_new_features)
    except (TransferError, CheckpointError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    warnings.filterwarnings("ignore", category=UserWarning, module="spconv")
    sys.exit(main())
