"""BEV-MAE pre-training for OpenPCDet sparse-conv encoders."""
from .version import __version__
from .compat import spconv_cpu as _spconv_cpu

_spconv_cpu.apply()

from .compat import openpcdet as _openpcdet  # noqa: E402

_openpcdet.register_if_available()  # into OpenPCDet's registries, when pcdet is importable

__all__ = ["__version__"]
