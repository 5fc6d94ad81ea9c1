"""Prepare datasets for BEV-MAE pre-training.

    python tools/create_infos.py nuscenes --root data/nuscenes --version v1.0-trainval [--max_sweeps 10] [--split all]
        nuScenes tables -> DATA_PATH/VERSION/nuscenes_infos_10sweeps_{train,val}.pkl (needs nuscenes-devkit);
        --split all: every scene on disk -> nuscenes_infos_10sweeps_all.pkl
    python tools/create_infos.py waymo --raw DIR_OF_TFRECORDS --out data/waymo [--workers 8] [--split auto]
        Waymo tfrecords -> OpenPCDet's processed layout (no TensorFlow); finished sequences are skipped. Each file
        goes to the split OUT/ImageSets/<split>.txt lists it in (copy OpenPCDet's data/waymo/ImageSets first),
        else its folder's name says (training / validation / testing); one neither places stops the run before
        anything is written, unless --unlisted train|val|test names its split

The builders import nothing but numpy and their own libraries (the devkit, protobuf), so this script also runs
in an environment without torch, e.g. one made just for the devkit, which pins numpy < 2.
"""
import argparse
import importlib
import importlib.util
import json
import sys
import types
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DATASETS = REPO / "pcdet_bevmae" / "datasets"
PRIVATE = "_bevmae"  # the package's name when its files are imported without its __init__


def _load(module):
    """pcdet_bevmae.datasets.<module>, or, where the package cannot be imported (no torch in a builder-only
    environment), the same module imported under PRIVATE's parent packages, whose __init__ files (which
    import torch) are not run; its own imports inside the package (records/) load the same way."""
    try:
        return importlib.import_module(f"pcdet_bevmae.datasets.{module}")
    except ImportError:
        pass
    for name, folder in ((PRIVATE, REPO / "pcdet_bevmae"), (f"{PRIVATE}.datasets", DATASETS)):
        if name not in sys.modules:
            parent = types.ModuleType(name)
            parent.__path__ = [str(folder)]
            sys.modules[name] = parent
    return importlib.import_module(f"{PRIVATE}.datasets.{module}")


def _version():
    """pcdet_bevmae/version.py on its own (it imports nothing, so --version needs no torch)."""
    spec = importlib.util.spec_from_file_location("_bevmae_version", REPO / "pcdet_bevmae" / "version.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    _version().add_version_flag(parser)
    sub = parser.add_subparsers(dest="dataset", required=True)

    nus = sub.add_parser("nuscenes", help="nuScenes info files from the raw tables (nuscenes-devkit)")
    nus.add_argument("--root", default="data/nuscenes",
                     help="DATA_PATH: holds VERSION/ (the tables in VERSION/VERSION/, samples/, sweeps/)")
    nus.add_argument("--version", default="v1.0-trainval", choices=["v1.0-trainval", "v1.0-test", "v1.0-mini"])
    nus.add_argument("--max_sweeps", type=int, default=10, help="key frame + MAX_SWEEPS - 1 sweeps per info")
    nus.add_argument("--split", choices=["official", "all"], default="official",
                     help="official: the release's splits, one info file each; all: every scene on disk in one file, "
                          "nuscenes_infos_<S>sweeps_all.pkl, for pre-training")
    nus.add_argument("--no_annos", action="store_true", help="leave the boxes out of the infos")
    nus.add_argument("--quiet", action="store_true")

    way = sub.add_parser("waymo", help="Waymo tfrecords -> processed layout, without TensorFlow")
    way.add_argument("--raw", required=True, help="a folder of *.tfrecord files (searched recursively) or one file")
    way.add_argument("--out", default="data/waymo", help="DATA_PATH of the Waymo dataset config")
    way.add_argument("--processed_tag", default="waymo_processed_data_v0_5_0")
    way.add_argument("--workers", type=int, default=None, help="parallel processes (default: all cores)")
    way.add_argument("--split", default="auto",
                     help="ImageSets split of these files: train, val, test, or auto (already listed in "
                          "OUT/ImageSets/<split>.txt, else the folder name training/validation/testing; a file "
                          "neither tells is refused unless --unlisted names its split)")
    way.add_argument("--unlisted", choices=["train", "val", "test"], default=None,
                     help="--split auto: the split of files that no ImageSets list and no folder name places "
                          "(default: refuse, naming the lists to copy: OpenPCDet's data/waymo/ImageSets)")
    way.add_argument("--no_verify_crc", action="store_true", help="skip the record checksums")
    way.add_argument("--quiet", action="store_true")
    return parser.parse_args(argv)


def main(argv=None):
    args = parse_args(argv)
    if args.dataset == "nuscenes":
        builder = _load("nuscenes_infos")
        try:
            summary = builder.build_nuscenes_infos(args.root, args.version, max_sweeps=args.max_sweeps,
                                                   with_annos=not args.no_annos, verbose=not args.quiet,
                                                   split=args.split)
        except (ImportError, FileNotFoundError, ValueError) as err:
            raise SystemExit(f"create_infos nuscenes: {err}")
        print(json.dumps(summary, indent=1))
        return 0
    convert = _load("waymo_convert")
    try:
        summary = convert.convert_tfrecords(args.raw, args.out, processed_tag=args.processed_tag,
                                            workers=args.workers, split=args.split, unlisted=args.unlisted,
                                            verify_crc=not args.no_verify_crc, progress=not args.quiet)
    except (FileNotFoundError, ValueError) as err:
        raise SystemExit(f"create_infos waymo: {err}")
    return 1 if summary["failed"] else 0


if __name__ == "__main__":
    sys.exit(main())
