"""Generate ray-cast demo LiDAR data: processed-Waymo layout or a folder of raw scans."""
import argparse
import json
import shutil
import sys
from pathlib import Path

try:
    import pcdet_bevmae  # noqa: F401
except ImportError:
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pcdet_bevmae.version import add_version_flag  # noqa: E402

from pcdet_bevmae.demo import write_folder, write_waymo_processed

META_FILE = "demo_meta.json"
PROCESSED_TAG = "waymo_processed_data_v0_5_0"
GENERATOR_VERSION = 1  # bump when the generator's output changes


def parse_args(argv=None):
    parser = argparse.ArgumentParser(description=__doc__)
    add_version_flag(parser)
    parser.add_argument("--out", default="data/demo", help="output directory")
    parser.add_argument("--num_frames", type=int, default=24, help="total number of frames")
    parser.add_argument("--frames_per_sequence", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--num_beams", type=int, default=32)
    parser.add_argument("--azimuth_steps", type=int, default=1024)
    parser.add_argument("--format", choices=("waymo", "bin", "npy"), default="waymo")
    parser.add_argument("--no_annos", action="store_true", help="waymo format: leave out 'annos'")
    parser.add_argument("--num_features", type=int, default=5,
                        help="bin/npy format: number of leading columns kept of x, y, z, intensity, elongation, NLZ_flag")
    parser.add_argument("--force", action="store_true", help="regenerate even if up to date")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    return parser.parse_args(argv)


def settings_of(args):
    return {"generator_version": GENERATOR_VERSION, "format": args.format, "num_frames": args.num_frames,
            "frames_per_sequence": args.frames_per_sequence if args.format == "waymo" else None,
            "seed": args.seed, "num_beams": args.num_beams, "azimuth_steps": args.azimuth_steps,
            "annos": not args.no_annos if args.format == "waymo" else None,
            "num_features": args.num_features if args.format != "waymo" else None}


def frame_files(out, fmt):
    if fmt == "waymo":
        return list((out / PROCESSED_TAG).glob("segment-demo*/[0-9][0-9][0-9][0-9].npy"))
    return list(out.glob(f"[0-9][0-9][0-9][0-9][0-9][0-9].{fmt}"))


def remove_previous(out):
    """Delete what an earlier run wrote here, so no stale frame outlives a smaller regeneration."""
    if not (out / META_FILE).is_file():
        return
    for seq_dir in (out / PROCESSED_TAG).glob("segment-demo*_with_camera_labels"):
        shutil.rmtree(seq_dir)
    for fmt in ("bin", "npy"):
        for path in frame_files(out, fmt):
            path.unlink()


def up_to_date(out, settings):
    meta_path = out / META_FILE
    if not meta_path.is_file():
        return None
    meta = json.loads(meta_path.read_text())
    if meta.get("settings") != settings or len(frame_files(out, settings["format"])) != settings["num_frames"]:
        return None
    return meta


def sequence_lengths(num_frames, frames_per_sequence):
    full, rest = divmod(num_frames, frames_per_sequence)
    return [frames_per_sequence] * full + ([rest] if rest else [])


def generate(out, args):
    common = dict(seed=args.seed, num_beams=args.num_beams, azimuth_steps=args.azimuth_steps,
                  progress=not args.quiet)
    if args.format == "waymo":
        lengths = sequence_lengths(args.num_frames, args.frames_per_sequence)
        return write_waymo_processed(out, len(lengths), lengths, with_annos=not args.no_annos,
                                     processed_tag=PROCESSED_TAG, **common)
    return write_folder(out, args.num_frames, fmt=args.format, num_features=args.num_features, **common)


def main(argv=None):
    args = parse_args(argv)
    if args.num_frames < 1 or args.frames_per_sequence < 1:
        raise SystemExit("--num_frames and --frames_per_sequence must be positive")
    out = Path(args.out)
    settings = settings_of(args)
    meta = None if args.force else up_to_date(out, settings)
    if meta is not None:
        print(f"{out}: already holds {args.num_frames} {args.format} frames with these settings "
              f"({meta['mean_points']:.0f} points per frame on average); use --force to regenerate")
        return
    remove_previous(out)
    summary = generate(out, args)
    meta = {"settings": settings, "mean_points": summary["mean_points"]}
    (out / META_FILE).write_text(json.dumps(meta, indent=2) + "\n")
    print(f"wrote {summary['num_frames']} {args.format} frames to {out} "
          f"({summary['mean_points']:.0f} points per frame on average)")


if __name__ == "__main__":
    main()
