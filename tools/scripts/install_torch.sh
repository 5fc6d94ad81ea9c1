#!/bin/sh
# torch for the virtualenv, as the Makefile's TORCH switch asks (docs/install.md):
#   install_torch.sh PYTHON MODE FALLBACK VERSION CPU_INDEX
# MODE auto: keep a torch PYTHON imports, else FALLBACK (cpu without a GPU, cuda with one); keep: never install,
# fail with the fix when there is none; cpu: the CPU build, from pip's configured sources when they hold it (a
# wheel on disk, offline), else from PyTorch's CPU wheel index; cuda: PyPI's default build (CUDA 12.x).
set -eu
PY=$1 MODE=$2 FALLBACK=$3 VERSION=$4 CPU_INDEX=$5

if "$PY" -c "import torch" 2>/dev/null; then
    HAVE=1
else
    HAVE=0
fi
case "$MODE" in
    keep)
        if [ "$HAVE" = 1 ]; then
            "$PY" -c "import torch; print(f'TORCH=keep: torch {torch.__version__}, CUDA {torch.version.cuda}')"
            exit 0
        fi
        echo "TORCH=keep: $PY cannot import torch. Install one into that environment, or let the virtualenv see" \
             "the system's: rm -rf .venv && make install VENV_ARGS=--system-site-packages TORCH=keep" >&2
        exit 1 ;;
    auto)
        if [ "$HAVE" = 1 ]; then
            "$PY" -c "import torch; print(f'keeping torch {torch.__version__}, CUDA {torch.version.cuda}')"
            exit 0
        fi
        MODE=$FALLBACK ;;
    cpu|cuda) ;;
    *)
        echo "TORCH=$MODE: use auto, keep, cpu or cuda" >&2
        exit 2 ;;
esac
if [ "$MODE" = cpu ]; then
    echo "installing torch $VERSION+cpu"
    "$PY" -m pip install -q "torch==$VERSION+cpu" 2>/dev/null \
        || "$PY" -m pip install -q "torch==$VERSION+cpu" --extra-index-url "$CPU_INDEX"
else
    echo "installing torch $VERSION (PyPI's build, CUDA 12.x)"
    "$PY" -m pip install -q "torch==$VERSION"
fi
