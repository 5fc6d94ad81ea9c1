"""BEV-MAE pre-training for OpenPCDet sparse-conv encoders."""
from .version import __version__
from .compat import spconv_cpu as _spconv_cpu

_spconv_cpu.apply()

__all__ = ["__version__"]
