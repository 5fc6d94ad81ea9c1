"""Fine-tune a stock OpenPCDet detector from a BEV-MAE checkpoint: the detector config and the flags of OpenPCDet's
tools/train.py go to OpenPCDet's own training; see `python tools/finetune.py --help`."""
import sys
import warnings
from pathlib import Path

try:
    import pcdet_bevmae  # noqa: F401
except ImportError:  # run from a checkout without `pip install -e .`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pcdet_bevmae.openpcdet.train import main

if __name__ == "__main__":
    warnings.filterwarnings("ignore", category=UserWarning, module="spconv")
    main()
