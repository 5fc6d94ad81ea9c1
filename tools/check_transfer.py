"""What a pre-trained checkpoint gives the encoder of a detector config; exit 0 only if every encoder weight loads.

    python tools/check_transfer.py --ckpt output/waymo/bevmae_pretrain/default/ckpt/checkpoint_epoch_20.pth \
        --cfg_file ../OpenPCDet/tools/cfgs/waymo_models/centerpoint.yaml

Builds the detector's VFE and BACKBONE_3D (OpenPCDet's classes when OpenPCDet is installed, else the project's
own VoxelBackBone8x / VoxelResBackBone8x / MeanVFE) and compares them with the checkpoint key by key: what
would load, shape mismatches, weights the checkpoint lacks, spconv 1.x layouts (converted on load).

`_BASE_CONFIG_` paths in the detector config resolve as OpenPCDet resolves them, from its tools/ folder: by
default the folder holding the config's `cfgs/` tree (OpenPCDet/tools for a stock config such as
OpenPCDet/tools/cfgs/waymo_models/centerpoint.yaml); use --base_dir for a config kept elsewhere.
A first layer that differs only in its last dim (the point features) is named with both feature lists and the
`tools/export_pretrained.py --keep_features ... [--zero_new_features]` command that fits it to the detector.
Exit status: 0 all encoder weights load, 1 some would not, 2 the checkpoint or config cannot be used.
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

from pcdet_bevmae.openpcdet.bridge import check_transfer
from pcdet_bevmae.checkpoints.files import CheckpointError
from pcdet_bevmae.transfer import TransferError


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_version_flag(parser)
    parser.add_argument("--ckpt", required=True, help="pre-trained checkpoint (model_state with backbone_3d.*)")
    parser.add_argument("--cfg_file", required=True, help="detector config (OpenPCDet's or the project's)")
    parser.add_argument("--base_dir", default=None,
                        help="folder _BASE_CONFIG_ paths are relative to (OpenPCDet/tools for stock configs)")
    parser.add_argument("--builder", choices=("auto", "openpcdet", "project"), default="auto",
                        help="whose encoder classes to build: OpenPCDet's if installed (auto), or the project's")
    return parser.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    try:
        return check_transfer(args.ckpt, args.cfg_file, base_dir=args.base_dir, builder=args.builder)
    except (TransferError, CheckpointError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    warnings.filterwarnings("ignore", category=UserWarning, module="spconv")
    sys.exit(main())
