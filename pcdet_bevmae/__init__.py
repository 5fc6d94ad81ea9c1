"""BEV-MAE pre-training for OpenPCDet sparse-conv encoders."""
from .version import __version__
from .backends import spconv_wheels as _spconv_wheels

_spconv_wheels.check_single_spconv()

from .openpcdet import bridge as _openpcdet  # noqa: E402

_openpcdet.register_if_available()  # into OpenPCDet's registries, when pcdet is importable

__all__ = ["__version__"]
