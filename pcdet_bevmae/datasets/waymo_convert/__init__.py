"""Waymo Open Dataset tfrecords -> OpenPCDet's processed layout, without TensorFlow.

Only numpy and protobuf are needed (numba, when present, speeds up the record checksums). Entry points:
`convert_tfrecords(raw, out, ...)` (what `tools/create_infos.py waymo` runs), `convert_sequence`,
`read_records` / `write_records` (TFRecord framing), `parse_frame` / `message_classes` (the Frame messages) and
`range_image_to_points` (the geometry). The modules import nothing else of pcdet_bevmae but `records/`.
"""
from .convert import PROCESSED_TAG, ConversionError, convert_sequence, convert_tfrecords, frame_points
from .messages import message_classes, parse_frame
from .range_image import range_image_to_points
from ...records.tfrecord import TFRecordError, read_records, write_records

__all__ = ["PROCESSED_TAG", "ConversionError", "convert_sequence", "convert_tfrecords", "frame_points",
           "message_classes", "parse_frame", "range_image_to_points", "TFRecordError", "read_records",
           "write_records"]
