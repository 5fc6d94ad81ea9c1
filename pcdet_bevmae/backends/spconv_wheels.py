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


# torch.version.cuda -> the setup.py extra of the spconv wheel built for it (spconv 2.3.8's CUDA wheels; the
# table of docs/install.md). A newer CUDA 12 takes the newest CUDA 12 wheel (CUDA's minor-version compatibility).
SPCONV_EXTRA_FOR_CUDA = {"11.8": "cu118", "12.1": "cu121", "12.4": "cu124", "12.6": "cu126"}
NEWEST_CUDA12_EXTRA = "cu126"


def spconv_extra_for_torch(cuda_version):
    """(extra, note): the spconv extra of setup.py ('cpu', 'cu118', ...) for a torch built for `cuda_version`
    (torch.version.cuda: '12.4', None for a CPU build), and a note when the pair is not one of the table's.
    Raises SpconvWheelError when no spconv wheel fits."""
    if not cuda_version:
        return "cpu", None
    version = ".".join((str(cuda_version).split(".") + ["0"])[:2])
    if version in SPCONV_EXTRA_FOR_CUDA:
        return SPCONV_EXTRA_FOR_CUDA[version], None
    major, minor = (int(part) if part.isdigit() else -1 for part in version.split("."))
    if major == 12 and minor > 6:
        return NEWEST_CUDA12_EXTRA, (f"torch is built for CUDA {version}, newer than the newest spconv wheel's "
                                     f"(12.6): {NEWEST_CUDA12_EXTRA}, a pair not in docs/install.md's table; run "
                                     "benchmarks/gpu.sh before trusting it")
    known = ", ".join(SPCONV_EXTRA_FOR_CUDA)
    raise SpconvWheelError(
        f"torch is built for CUDA {version}, and no spconv wheel fits it (spconv has wheels for CUDA {known}; a "
        f"newer CUDA 12 takes {NEWEST_CUDA12_EXTRA}). Install a torch built for one of those (torch.version.cuda) "
        "and keep it with `make install TORCH=keep`, or name the wheel: `make install SPCONV_EXTRA=<cpu|cu118|cu121|"
        "cu124|cu126>`")


def wheel_for_torch(cuda_version):
    """The spconv wheel that fits a torch built for `cuda_version` ('12.4', None for a CPU build), or None when
    none does."""
    try:
        extra, _ = spconv_extra_for_torch(cuda_version)
    except SpconvWheelError:
        return None
    return "spconv" if extra == "cpu" else f"spconv-{extra}"


_ASK_TORCH = object()


def check_single_spconv(distributions=None, cuda_version=_ASK_TORCH):
    """Raises SpconvWheelError when more than one spconv wheel is installed, with the uninstall that fixes it.
    `cuda_version` (torch.version.cuda) is asked of torch only then, so the check imports no torch."""
    wheels = installed_spconv_wheels(distributions)
    if len(wheels) < 2:
        return wheels
    if cuda_version is _ASK_TORCH:
        cuda_version = torch_cuda_version()
    fits = wheel_for_torch(cuda_version) or "no spconv wheel"
    keep = fits if fits in wheels else wheels[0]
    others = [w for w in wheels if w != keep]
    raise SpconvWheelError(
        f"{len(wheels)} spconv wheels are installed ({', '.join(wheels)}); they share one `spconv` folder, so "
        f"at most one may be. Keep the one for your torch (torch.version.cuda {cuda_version or 'None: CPU build'}"
        f" -> {fits}): pip uninstall -y {' '.join(wheels)} && pip install {keep}  (uninstall all of them: removing "
        f"only {', '.join(others)} would delete files {keep} needs), or `make install SPCONV_EXTRA=<cpu|cu118|"
        "cu121|cu124|cu126>`, which does the same")


def main(argv=None):
    """`python pcdet_bevmae/backends/spconv_wheels.py --extra | --wheel`: the spconv extra (cpu, cu124, ...) or wheel
    for the torch this Python imports; the Makefile's SPCONV_EXTRA=auto. A note goes to stderr; exit 1 when no
    wheel fits."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv not in (["--extra"], ["--wheel"]):
        print("usage: python pcdet_bevmae/backends/spconv_wheels.py --extra | --wheel", file=sys.stderr)
        return 2
    try:
        extra, note = spconv_extra_for_torch(torch_cuda_version())
    except SpconvWheelError as err:
        print(f"SPCONV_EXTRA=auto: {err}", file=sys.stderr)
        return 1
    if note:
        print(f"SPCONV_EXTRA=auto: note: {note}", file=sys.stderr)
    print(extra if argv == ["--extra"] else ("spconv" if extra == "cpu" else f"spconv-{extra}"))
    return 0


if __name__ == "__main__":
    # Run as a file: its folder (this package's backends/) is sys.path[0]; leave it out before torch imports.
    sys.path[:] = [p for p in sys.path if Path(p or ".").resolve() != Path(__file__).resolve().parent]
    sys.exit(main())
