"""Evaluating a fine-tuned detector: OpenPCDet's own tools/test.py, run as OpenPCDet runs it (from its tools/ folder).

    python tools/evaluate.py --cfg_file ../OpenPCDet/tools/cfgs/waymo_models/centerpoint.yaml --ckpt CKPT [test.py flags]

Every flag is test.py's. Two things differ from calling it directly: `--cfg_file`, `--ckpt` and `--ckpt_dir` may
be given relative to the working directory, and torch's weights-only loader accepts the numpy scalars that
OpenPCDet's checkpoints hold in `optimizer_state` (torch >= 2.6 loads weights-only by default, and test.py then
cannot read the checkpoint OpenPCDet's training wrote). The detector is stock: nothing of the plugin is needed.
"""
import sys
from pathlib import Path

from .openpcdet_train import HandOffError, _opc_cfg_path, openpcdet_tools_dir, run_openpcdet_script

_PATHS = ("--cfg_file", "--ckpt", "--ckpt_dir")


def openpcdet_test_argv(argv, tools_dir):
    """argv for OpenPCDet's test.py run from `tools_dir`: --cfg_file relative to it when the config lies there (so
    OpenPCDet's output/<group>/<cfg> naming holds), else absolute; --ckpt and --ckpt_dir absolute."""
    argv, out, i = list(argv), [], 0
    while i < len(argv):
        token = argv[i]
        if token == "--set":
            return out + argv[i:]
        flag, value = token.split("=", 1) if token.startswith("--") and "=" in token else (token, None)
        if flag in _PATHS:
            if value is None and i + 1 < len(argv):
                value, i = argv[i + 1], i + 1
            if value is not None:
                value = (_opc_cfg_path(value, tools_dir) if flag == "--cfg_file"
                         else str(Path(value).expanduser().resolve()))
        elif flag == "--local-rank":
            flag = "--local_rank"
        out += [flag] if value is None else [flag, value]
        i += 1
    return out


def main(argv=None):
    from ..engine.checkpoint import numpy_scalars_allowed
    from . import openpcdet

    argv = list(sys.argv[1:] if argv is None else argv)
    if not openpcdet.pcdet_importable():
        raise SystemExit("evaluation runs OpenPCDet's tools/test.py: install OpenPCDet from its source "
                         "(github.com/open-mmlab/OpenPCDet: `pip install -r requirements.txt && python setup.py "
                         "develop`) or set OPENPCDET_ROOT to the checkout")
    if not openpcdet.available():
        raise SystemExit(f"OpenPCDet is installed but not usable: {openpcdet.unavailable_reason()}")
    try:
        tools_dir = openpcdet_tools_dir()
    except HandOffError as err:
        raise SystemExit(str(err))
    with numpy_scalars_allowed():
        run_openpcdet_script(tools_dir, openpcdet_test_argv(argv, tools_dir), "test.py")
    return 0
