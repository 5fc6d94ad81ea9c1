"""Exactly one spconv wheel in the environment.

spconv ships one wheel per build (`spconv` for CPU, `spconv-cu118`, `spconv-cu121`, ...), all of which install the
same `spconv` package folder: with two of them installed, the files of one overwrite the other's and `import
spconv` mixes builds. The package refuses to import then, naming the wheels and the command that leaves one.
"""
import os
import re
import sys
from importlib import metadata
from pathlib import Path

_SPCONV_WHEEL = re.compile(r"^spconv(-cu\d+)?$")


class SpconvWheelError(ImportError):
    pass


def _normalized(name):
    return re.sub(r"[-_.]+", "-", name).lower()


def _spconv_distributions():
    """The installed distributions whose metadata folder on sys.path starts with `spconv` (a directory listing
    per path entry: reading every distribution's metadata would slow every import of the package down)."""
    found = []
    for entry in sys.path:
        try:
            names = os.listdir(entry or ".")
        except OSError:
            continue
        for name in names:
            if name.lower().startswith("spconv") and name.endswith((".dist-info", ".egg-info")):
                found.append(metadata.PathDistribution(Path(entry or ".") / name))
    return found


def installed_spconv_wheels(distributions=None):
    """Sorted names of the spconv wheels installed (spconv, spconv-cu121, ...)."""
    dists = _spconv_distributions() if distributions is None else distributions
    names = set()
    for dist in dists:
        try:
            name = _normalized(dist.metadata.get("Name") or "")
        except (AttributeError, OSError, ValueError):  # a broken distribution's metadata: not ours to judge
            continue
        if _SPCONV_WHEEL.match(name):
            names.add(name)
    return sorted(names)


def torch_cuda_version():
    import torch

    return torch.version.cuda


def wheel_for_torch(cuda_version):
    """The spconv wheel that fits a torch built for `cuda_version` ('12.4', None for a CPU build)."""
    if not cuda_version:
        return "spconv"
    major, minor = (cuda_version.split(".") + ["0"])[:2]
    return f"spconv-cu{major}{minor}"


def check_single_spconv(distributions=None, cuda_version=None):
    """Raises SpconvWheelError when more than one spconv wheel is installed, with the uninstall that fixes it."""
    wheels = installed_spconv_wheels(distributions)
    if len(wheels) < 2:
        return wheels
    fits = wheel_for_torch(cuda_version)
    keep = fits if fits in wheels else wheels[0]
    others = [w for w in wheels if w != keep]
    raise SpconvWheelError(
        f"{len(wheels)} spconv wheels are installed ({', '.join(wheels)}); they share one `spconv` folder, so "
        f"at most one may be. Keep the one for your torch (torch.version.cuda {cuda_version or 'None: CPU build'}"
        f" -> {fits}): pip uninstall -y {' '.join(wheels)} && pip install {keep}  (uninstall all of them: removing "
        f"only {', '.join(others)} would delete files {keep} needs), or `make install SPCONV_EXTRA=<cpu|cu118|"
        "cu121|cu124|cu126>`, which does the same")
