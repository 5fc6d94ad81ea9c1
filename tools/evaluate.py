"""Evaluate a fine-tuned detector with OpenPCDet's own tools/test.py (its flags); see
pcdet_bevmae/openpcdet/evaluate.py for what differs from running test.py directly."""
import sys
import warnings
from pathlib import Path

try:
    import pcdet_bevmae  # noqa: F401
except ImportError:  # run from a checkout without `pip install -e .`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pcdet_bevmae.openpcdet.evaluate import main

if __name__ == "__main__":
    warnings.filterwarnings("ignore", category=UserWarning, module="spconv")
    sys.exit(main())
