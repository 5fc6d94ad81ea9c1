"""TFRecord files and the protobuf wire format, read without TensorFlow: Waymo's scans and TensorBoard's event
files both come in them. Only numpy is needed (numba, when present, speeds up the record checksums)."""
