"""The loss curve of a pre-training run, from its TensorBoard event files (no tensorboard needed).

    python tools/loss_curve.py OUTPUT_DIR [OUTPUT_DIR ...] [--tag train/loss] [--windows 10] [--plot curve.png]
    python tools/loss_curve.py PROBE.json     # the fine-tuning loss of each run of tools/probe.py --finetune --json

Prints, per run, the mean of the tag over `--windows` equal runs of consecutive iterations (first and last
iteration of each), and the last window's mean against the one before it (a curve that has flattened changes
little there).
"""
import argparse
import sys
from pathlib import Path

try:
    import pcdet_bevmae  # noqa: F401
except ImportError:  # run from a checkout without `pip install -e .`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pcdet_bevmae.version import add_version_flag  # noqa: E402


def main(argv=None):
    from pcdet_bevmae.viz.loss_curve import EventFileError, read_scalars

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_version_flag(parser)
    parser.add_argument("runs", nargs="+", help="output directories of tools/train.py (their tensorboard/ folder), "
                                                "or --json files of tools/probe.py --finetune (each run's loss)")
    parser.add_argument("--tag", default="train/loss")
    parser.add_argument("--windows", type=int, default=10)
    parser.add_argument("--plot", default=None, help="also draw the curves (per-iteration and window means) here")
    args = parser.parse_args(argv)
    if args.windows < 2:
        parser.error("--windows must be at least 2")
    curves = {}
    for run in args.runs:
        try:
            found = _probe_curves(run) if run.endswith(".json") else {run: read_scalars(run, args.tag)}
        except (FileNotFoundError, EventFileError, KeyError, ValueError) as err:
            raise SystemExit(f"tools/loss_curve.py: {err}")
        for name, (steps, values) in found.items():
            curves[name] = _report(name, steps, values, args)
    if args.plot:
        _plot(curves, args.tag, args.plot)
        print(f"wrote {args.plot}")


def _probe_curves(path):
    """The fine-tuning loss of every run in a `tools/probe.py --finetune --json` file, by init, frames and seed."""
    import json

    import numpy as np

    runs = json.loads(Path(path).read_text())["runs"]
    return {f"{path} {r.get('variant', r['init'])} frames {r['train_frames']} seed {r['seed']}":
            (np.arange(1, len(r["loss_curve"]) + 1), np.asarray(r["loss_curve"], dtype=np.float64)) for r in runs}


def _report(run, steps, values, args):
    from pcdet_bevmae.viz.loss_curve import window_means

    if len(values) < args.windows:
        raise SystemExit(f"tools/loss_curve.py: {run}: {len(values)} values, fewer than --windows")
    windows = window_means(steps, values, args.windows)
    print(f"{run}: {len(values)} iterations")
    print("  " + "  ".join(f"{a}-{b}: {m:.4f}" for a, b, m in windows))
    print(f"  last window / the one before: {windows[-1][2] / windows[-2][2]:.3f}")
    return steps, values, windows


def _plot(curves, tag, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4.5))
    for run, (steps, values, windows) in curves.items():
        line, = ax.plot(steps, values, lw=0.5, alpha=0.35)
        ax.plot([(a + b) / 2 for a, b, _ in windows], [m for _, _, m in windows], "o-", color=line.get_color(),
                label=Path(run).name)
    ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel(tag)
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
