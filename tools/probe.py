"""Does the pre-training help? Probe a frozen encoder's BEV features with a small center-heatmap head.

    python tools/probe.py --cfg_file cfgs/demo/bevmae_demo.yaml --data data/demo --compare CKPT --seeds 3

See pcdet_bevmae/probe/run.py for the protocol and `python tools/probe.py --help` for the flags.
"""
import sys
import warnings
from pathlib import Path

try:
    import pcdet_bevmae  # noqa: F401
except ImportError:  # run from a checkout without `pip install -e .`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pcdet_bevmae.probe.run import main

if __name__ == "__main__":
    warnings.filterwarnings("ignore", category=UserWarning, module="spconv")
    main()
