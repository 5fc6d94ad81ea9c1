"""Does the pre-training help? Probe a frozen encoder's BEV features with a small center-heatmap head.

    python tools/probe.py --cfg_file cfgs/demo/bevmae_demo.yaml --data data/demo --compare CKPT --seeds 3
    python tools/probe.py --cfg_file CFG --data LABELLED --val_data HELDOUT --finetune --compare CKPT \
        --train_frames 2,4,8,16,32 --seeds 5 --json sweep.json --plot sweep.png       # the encoder trains too
    python tools/probe.py --cfg_file CFG --data LABELLED --val_data HELDOUT --finetune --random --train_frames 8 \
        --variant NAME VARIANT_CFG CKPT [--variant ...]                               # ablations vs random init

See pcdet_bevmae/probe/run.py (frozen), cli.py (flags) and finetune.py / study.py (--finetune) for the protocols and `python tools/probe.py --help` for the flags.
"""
import sys
import warnings
from pathlib import Path

try:
    import pcdet_bevmae  # noqa: F401
except ImportError:  # run from a checkout without `pip install -e .`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pcdet_bevmae.version import version_requested, version_text

if __name__ == "__main__":
    if version_requested(sys.argv[1:]):  # the probe's own parser has no --version
        print(version_text())
        sys.exit(0)
    if "--report" in sys.argv[1:]:
        from pcdet_bevmae.probe.report import main   # joins JSON files: starts without torch
    else:
        from pcdet_bevmae.probe.cli import main
    warnings.filterwarnings("ignore", category=UserWarning, module="spconv")
    main(sys.argv[1:])
