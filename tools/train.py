"""BEV-MAE pre-training. Flags as OpenPCDet's tools/train.py; see `python tools/train.py --help`. A detector config is
handed to OpenPCDet's training, as tools/finetune.py does."""
import sys
import warnings
from pathlib import Path

try:
    import pcdet_bevmae  # noqa: F401
except ImportError:  # run from a checkout without `pip install -e .`
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from pcdet_bevmae.engine.train_cli import main

if __name__ == "__main__":
    warnings.filterwarnings("ignore", category=UserWarning, module="spconv")
    main()
