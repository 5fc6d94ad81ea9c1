"""CRC-32C (Castagnoli), as TFRecord framing uses it, and TFRecord's masked form.

Table-driven, compiled with numba when it is importable (about 1 GB/s; a Waymo frame is a few MB), else in plain
Python (correct, but some MB/s: fine for small files and tests).
"""
import numpy as np

POLYNOMIAL = 0x82F63B78  # reflected Castagnoli polynomial
MASK_DELTA = 0xA282EAD8


def _make_table():
    table = np.zeros(256, dtype=np.uint32)
    for i in range(256):
        crc = i
        for _ in range(8):
            crc = (crc >> 1) ^ POLYNOMIAL if crc & 1 else crc >> 1
        table[i] = crc
    return table


TABLE = _make_table()
_TABLE_LIST = [int(v) for v in TABLE]


def _crc32c_python(data):
    crc = 0xFFFFFFFF
    table = _TABLE_LIST
    for byte in data:
        crc = table[(crc ^ byte) & 0xFF] ^ (crc >> 8)
    return crc ^ 0xFFFFFFFF


try:
    from numba import njit

    @njit(cache=True, nogil=True)
    def _crc32c_kernel(buf, table):
        crc = np.uint32(0xFFFFFFFF)
        for i in range(buf.shape[0]):
            crc = table[(crc ^ buf[i]) & np.uint32(0xFF)] ^ (crc >> np.uint32(8))
        return crc ^ np.uint32(0xFFFFFFFF)
except ImportError:  # pragma: no cover - numba is a core dependency
    _crc32c_kernel = None

_SMALL = 64  # below this, the Python loop is cheaper than the call into compiled code


def crc32c(data):
    """CRC-32C of a bytes-like object, as an int."""
    if _crc32c_kernel is None or len(data) < _SMALL:
        return _crc32c_python(bytes(data))
    return int(_crc32c_kernel(np.frombuffer(data, dtype=np.uint8), TABLE))


def masked_crc32c(data):
    """TFRecord's masked CRC: rotate right by 15 bits and add a constant (mod 2**32)."""
    crc = crc32c(data)
    return ((((crc >> 15) | (crc << 17)) & 0xFFFFFFFF) + MASK_DELTA) & 0xFFFFFFFF
