"""Run one of OpenPCDet's own scripts with the plugin registered:

    python -m pcdet_bevmae.openpcdet.run_scripts ../OpenPCDet/tools/train.py --cfg_file cfgs/waymo/bevmae_pretrain.yaml

It runs SCRIPT as `python SCRIPT FLAGS` would, from the working directory (so a pre-training config's
`_BASE_CONFIG_: cfgs/dataset_configs/...` and `DATA_PATH: data/...` resolve in this repository when run from its
root), after `import pcdet_bevmae` (which registers BEVMAE, PointTokenVFE and the masking steps), and with torch's
weights-only loader accepting the numpy scalars OpenPCDet's own checkpoints hold (with torch >= 2.6 its train.py
otherwise starts over instead of resuming, and its evaluation cannot read the checkpoint it wrote). Nothing else
of OpenPCDet changes: its train.py still evaluates after training, which a BEV-MAE config cannot
(docs/finetuning.md, "Pre-training inside OpenPCDet").
Fine-tuning a detector needs none of this: `tools/finetune.py` hands it to OpenPCDet's train.py itself.
"""
import runpy
import sys
from pathlib import Path

USAGE = "usage: python -m pcdet_bevmae.openpcdet.run_scripts OPENPCDET/tools/SCRIPT.py [its flags ...]"


def run_script(script, argv):
    """`python script argv` in this process: its folder first on sys.path (OpenPCDet's tools import their
    siblings: _init_path, test, train_utils), numpy scalars allowed in torch.load."""
    from ..checkpoints.files import numpy_scalars_allowed

    script = Path(script)
    saved = list(sys.argv), list(sys.path)
    sys.argv = [str(script)] + list(argv)
    sys.path.insert(0, str(script.resolve().parent))
    try:
        with numpy_scalars_allowed():
            runpy.run_path(str(script), run_name="__main__")
    finally:
        sys.argv[:] = saved[0]
        sys.path[:] = saved[1]


def main(argv=None):
    from . import bridge as openpcdet

    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(f"{USAGE}\n\n{__doc__.strip()}")
        return 0 if argv else 2
    if not Path(argv[0]).is_file():
        raise SystemExit(f"{argv[0]}: no such file; give the path of one of OpenPCDet's scripts, e.g. "
                         "../OpenPCDet/tools/train.py")
    if not openpcdet.available():
        raise SystemExit(f"{argv[0]} needs OpenPCDet importable with the plugin registered: "
                         f"{openpcdet.unavailable_reason()}; install OpenPCDet into this environment "
                         "(docs/install.md)")
    run_script(argv[0], argv[1:])
    return 0


if __name__ == "__main__":
    sys.exit(main())
