"""TFRecord files without TensorFlow.

Each record is: uint64 length (little-endian), uint32 masked CRC-32C of those 8 bytes, `length` bytes of data,
uint32 masked CRC-32C of the data.
"""
import struct
from pathlib import Path

from .crc32c import masked_crc32c


class TFRecordError(ValueError):
    """A record that cannot be read: truncated file or checksum mismatch."""

    def __init__(self, path, index, reason):
        super().__init__(f"{path}: record {index}: {reason}")
        self.path, self.index, self.reason = str(path), index, reason


def read_records(path, verify_crc=True):
    """Yield the data of each record of a TFRecord file, checking both checksums unless told not to."""
    path = Path(path)
    with open(path, "rb") as f:
        index = 0
        while True:
            header = f.read(12)
            if not header:
                return
            if len(header) < 12:
                raise TFRecordError(path, index, f"truncated header ({len(header)} of 12 bytes)")
            length, length_crc = struct.unpack("<QI", header)
            if verify_crc and masked_crc32c(header[:8]) != length_crc:
                raise TFRecordError(path, index, "length checksum mismatch (not a TFRecord file, or corrupt)")
            data = f.read(length)
            footer = f.read(4)
            if len(data) < length or len(footer) < 4:
                raise TFRecordError(path, index, f"truncated data ({len(data)} of {length} bytes)")
            if verify_crc and masked_crc32c(data) != struct.unpack("<I", footer)[0]:
                raise TFRecordError(path, index, "data checksum mismatch (corrupt file)")
            yield data
            index += 1


def encode_record(data):
    data = bytes(data)
    header = struct.pack("<Q", len(data))
    return header + struct.pack("<I", masked_crc32c(header)) + data + struct.pack("<I", masked_crc32c(data))


def write_records(path, records):
    """Write an iterable of bytes as a TFRecord file."""
    with open(path, "wb") as f:
        for data in records:
            f.write(encode_record(data))
