"""The small value checks every section of the schema shares; each raises a ConfigError naming the key."""
from ..config import ConfigError


def _unknown(section, keys, allowed):
    extra = sorted(set(keys) - set(allowed))
    if extra:
        raise ConfigError(f"{section}: unknown key(s) {extra}; allowed: {sorted(allowed)} (see pcdet_bevmae/defaults.py)")


def _is_number(value):
    return not isinstance(value, bool) and isinstance(value, (int, float))


def _check_ratio(prefix, ratio):
    if not _is_number(ratio) or not 0 < ratio < 1:
        raise ConfigError(f"{prefix}.MASK_RATIO = {ratio!r}: must be a number in (0, 1), e.g. 0.7")


def _positive_int(key, value, hint):
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ConfigError(f"{key} = {value!r}: a positive integer ({hint})")


def _check_bool(key, value):
    if not isinstance(value, bool):
        raise ConfigError(f"{key} = {value!r}: True or False")


def _fill(section, defaults):
    """`section` with the defaults it lacks filled in (in place); returns it."""
    for key, default in defaults.items():
        section.setdefault(key, default)
    return section
