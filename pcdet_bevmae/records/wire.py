"""The protobuf wire format, read by hand where a message class would be slower or is not at hand."""


class WireError(ValueError):
    """Bytes that are not a valid protobuf message."""


def read_varint(buf, pos):
    """(value, position after it) of the varint at `pos`."""
    value, shift = 0, 0
    while True:
        if pos >= len(buf):
            raise WireError("truncated varint")
        byte = buf[pos]
        pos += 1
        value |= (byte & 0x7F) << shift
        if byte < 0x80:
            return value, pos
        shift += 7


def fields(buf):
    """(field number, wire type, value) of each field of one message: an int for varints, bytes otherwise."""
    pos = 0
    while pos < len(buf):
        key, pos = read_varint(buf, pos)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, pos = read_varint(buf, pos)
        elif wire in (1, 5):
            size = 8 if wire == 1 else 4
            value, pos = buf[pos:pos + size], pos + size
        elif wire == 2:
            length, pos = read_varint(buf, pos)
            value, pos = buf[pos:pos + length], pos + length
        else:
            raise WireError(f"unsupported wire type {wire}")
        if pos > len(buf):
            raise WireError(f"field {number} runs past the end of the message")
        yield number, wire, value
