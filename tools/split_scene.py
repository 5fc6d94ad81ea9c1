r"""Split the labelled frames of nuScenes scene(s) in time into parts that share no object.

    python tools/split_scene.py --data data/nuscenes_0916 --version v1.0-mini --out data/real0916 \
        --part pretrain=0-13 --part validation=16-26 --part test=29-40

Frames (every info of DATA_PATH/VERSION, one-sweep infos from `tools/create_infos.py nuscenes --max_sweeps 1`) are
ordered by timestamp; --part NAME=FIRST-LAST takes those frame indices (both included); frames between parts are
unused. Each part after the first loses every object (instance_token) seen in the parts given before it: its boxes
leave the labels and its points (box enlarged by --margin in l, w, h) leave the scan. Each part is written as a
DATA_PATH OUT/NAME (VERSION/<--train_info> holds its infos, VERSION/<--val_info> is empty), usable as
`tools/probe.py --data OUT/pretrain --val_data OUT/test`; OUT/split.json says what was kept and removed.
See pcdet_bevmae/datasets/scene_split.py.
"""
import argparse
import importlib
import importlib.util
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _load():
    """pcdet_bevmae.datasets.scene_split, or the file on its own where the package (torch) cannot be imported."""
    try:
        return importlib.import_module("pcdet_bevmae.datasets.scene_split")
    except ImportError:
        pass
    spec = importlib.util.spec_from_file_location("_bevmae_scene_split",
                                                  REPO / "pcdet_bevmae" / "datasets" / "scene_split.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


class _NuScenesOrOwnVersion(argparse.Action):
    """--version VERSION is the nuScenes version, as in create_infos.py nuscenes; --version alone prints this
    package's, as in every other tool (pcdet_bevmae/version.py, loaded on its own: it imports nothing)."""

    def __call__(self, parser, namespace, values, option_string=None):
        if values is None:
            spec = importlib.util.spec_from_file_location("_bevmae_version", REPO / "pcdet_bevmae" / "version.py")
            mod = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(mod)
            print(mod.version_text())
            parser.exit()
        setattr(namespace, self.dest, values)


def parse_args(argv=None, split=None):
    split = split or _load()
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", required=True, help="DATA_PATH of the source: VERSION/ holds the info files")
    parser.add_argument("--version", nargs="?", const=None, default="v1.0-mini", action=_NuScenesOrOwnVersion,
                        choices=["v1.0-trainval", "v1.0-test", "v1.0-mini"],
                        help="nuScenes version of the source (default v1.0-mini); alone: print the pcdet_bevmae "
                             "version and exit")
    parser.add_argument("--part", action="append", required=True, metavar="NAME=FIRST-LAST",
                        help="a part: frame indices in time order, both included (repeat; earlier parts win)")
    parser.add_argument("--out", required=True, help="output folder: one DATA_PATH per part and split.json")
    parser.add_argument("--tables", default=None,
                        help="folder of the raw tables (sample_annotation.json); default DATA_PATH/VERSION/VERSION")
    parser.add_argument("--infos", nargs="+", default=None,
                        help="info files in DATA_PATH/VERSION to split (default: every nuscenes_infos_*.pkl)")
    parser.add_argument("--train_info", default=split.DEFAULT_TRAIN_INFO,
                        help="the info file name of each part: the dataset config's INFO_PATH train list")
    parser.add_argument("--val_info", default=split.DEFAULT_VAL_INFO,
                        help="an empty info file written beside it (INFO_PATH's test list); '' writes none")
    parser.add_argument("--margin", type=float, default=split.DEFAULT_MARGIN,
                        help="metres added to a removed box's length, width and height before its points are cut")
    parser.add_argument("--count_xy", type=float, default=25.6,
                        help="split.json also counts boxes with |x|, |y| <= this and >= 1 lidar point")
    parser.add_argument("--force", action="store_true", help="replace an earlier split in OUT")
    parser.add_argument("--quiet", action="store_true")
    return parser.parse_args(argv)


def print_summary(summary):
    print(f"{summary['frames']} frames; gap frames {summary['gap_frames']}; split.json frame lists "
          f"{summary['frame_list_sha256'][:12]}")
    for name, part in summary["parts"].items():
        first, last = part["range"]
        print(f"{name} ({first}-{last}): {part['num_frames']} frames, boxes {part['boxes_per_class']}, within "
              f"{summary['count_range']['xy_limit_m']} m with >= 1 point {part['boxes_per_class_in_range']}; "
              f"removed {part['num_instances_removed']} instances, {part['boxes_removed']} boxes, "
              f"{part['points_removed']} points ({part['frames_rewritten']} scans rewritten)")


def main(argv=None):
    split = _load()
    args = parse_args(argv, split)
    try:
        summary = split.split_scene(args.data, args.version, args.part, args.out, tables=args.tables,
                                    info_names=args.infos, train_info=args.train_info, val_info=args.val_info,
                                    margin=args.margin, count_xy=args.count_xy, force=args.force)
    except (split.SplitError, FileNotFoundError) as err:
        raise SystemExit(f"split_scene: {err}")
    if not args.quiet:
        print_summary(summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
