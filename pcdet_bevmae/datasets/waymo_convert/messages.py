"""The part of the Waymo Open Dataset's `Frame` message the conversion reads, as protobuf classes built at run
time (no protoc, no generated code, no TensorFlow).

Field names and numbers are those of the dataset's message definitions (waymo_open_dataset/dataset.proto and
label.proto, proto2, package waymo.open_dataset). Enum fields are declared as int32, which has the same wire
encoding; every field left out here (camera images, projected labels, maps, ...) is skipped by the parser.
The classes live in a private descriptor pool, so they never clash with an installed waymo-open-dataset.
"""
from google.protobuf import descriptor_pb2, descriptor_pool

PACKAGE = "waymo.open_dataset"

# Laser names (LaserName.Name) and label types (Label.Type).
LASER_NAMES = {1: "TOP", 2: "FRONT", 3: "SIDE_LEFT", 4: "SIDE_RIGHT", 5: "REAR"}
TOP = 1
# OpenPCDet's class names by Label.Type; 'unknown' boxes are dropped from the infos.
LABEL_TYPE_NAMES = ["unknown", "Vehicle", "Pedestrian", "Sign", "Cyclist"]

_T = descriptor_pb2.FieldDescriptorProto
_SCALARS = {"double": _T.TYPE_DOUBLE, "float": _T.TYPE_FLOAT, "int64": _T.TYPE_INT64, "int32": _T.TYPE_INT32,
            "bool": _T.TYPE_BOOL, "string": _T.TYPE_STRING, "bytes": _T.TYPE_BYTES}

# message -> [(field, number, type or message name, repeated, packed)]
SCHEMA = {
    "MatrixShape": [("dims", 1, "int32", True, False)],
    "MatrixFloat": [("data", 1, "float", True, True), ("shape", 2, "MatrixShape", False, False)],
    "Transform": [("transform", 1, "double", True, False)],
    "CameraCalibration": [
        ("name", 1, "int32", False, False), ("intrinsic", 2, "double", True, False),
        ("extrinsic", 3, "Transform", False, False), ("width", 4, "int32", False, False),
        ("height", 5, "int32", False, False)],
    "LaserCalibration": [
        ("name", 1, "int32", False, False), ("beam_inclinations", 2, "double", True, False),
        ("beam_inclination_min", 3, "double", False, False), ("beam_inclination_max", 4, "double", False, False),
        ("extrinsic", 5, "Transform", False, False)],
    "Context": [
        ("name", 1, "string", False, False), ("camera_calibrations", 2, "CameraCalibration", True, False),
        ("laser_calibrations", 3, "LaserCalibration", True, False)],
    "RangeImage": [
        ("range_image", 1, "MatrixFloat", False, False),  # deprecated uncompressed form
        ("range_image_compressed", 2, "bytes", False, False),
        ("camera_projection_compressed", 3, "bytes", False, False),
        ("range_image_pose_compressed", 4, "bytes", False, False)],
    "Laser": [
        ("name", 1, "int32", False, False), ("ri_return1", 2, "RangeImage", False, False),
        ("ri_return2", 3, "RangeImage", False, False)],
    "Label.Box": [
        ("center_x", 1, "double", False, False), ("center_y", 2, "double", False, False),
        ("center_z", 3, "double", False, False), ("width", 4, "double", False, False),
        ("length", 5, "double", False, False), ("height", 6, "double", False, False),
        ("heading", 7, "double", False, False)],
    "Label.Metadata": [
        ("speed_x", 1, "double", False, False), ("speed_y", 2, "double", False, False),
        ("accel_x", 3, "double", False, False), ("accel_y", 4, "double", False, False),
        ("speed_z", 5, "double", False, False), ("accel_z", 6, "double", False, False)],
    "Label": [
        ("box", 1, "Label.Box", False, False), ("metadata", 2, "Label.Metadata", False, False),
        ("type", 3, "int32", False, False), ("id", 4, "string", False, False),
        ("detection_difficulty_level", 5, "int32", False, False),
        ("tracking_difficulty_level", 6, "int32", False, False),
        ("num_lidar_points_in_box", 7, "int32", False, False),
        ("num_top_lidar_points_in_box", 13, "int32", False, False)],
    "Frame": [
        ("context", 1, "Context", False, False), ("timestamp_micros", 2, "int64", False, False),
        ("pose", 3, "Transform", False, False), ("lasers", 5, "Laser", True, False),
        ("laser_labels", 6, "Label", True, False)],
}


def _add_fields(message, fields):
    for name, number, kind, repeated, packed in fields:
        field = message.field.add(name=name, number=number)
        field.label = _T.LABEL_REPEATED if repeated else _T.LABEL_OPTIONAL
        if kind in _SCALARS:
            field.type = _SCALARS[kind]
        else:
            field.type = _T.TYPE_MESSAGE
            field.type_name = f".{PACKAGE}.{kind}"
        if packed:
            field.options.packed = True


def file_descriptor():
    fdp = descriptor_pb2.FileDescriptorProto(name="pcdet_bevmae_waymo_frame.proto", package=PACKAGE,
                                             syntax="proto2")
    top = {name: fdp.message_type.add(name=name) for name in SCHEMA if "." not in name}
    for full_name, fields in SCHEMA.items():
        parent, _, child = full_name.rpartition(".")
        message = top[parent].nested_type.add(name=child) if parent else top[full_name]
        _add_fields(message, fields)
    return fdp


def _message_class(pool, full_name):
    descriptor = pool.FindMessageTypeByName(f"{PACKAGE}.{full_name}")
    try:
        from google.protobuf.message_factory import GetMessageClass
    except ImportError:  # protobuf < 4.21
        from google.protobuf import message_factory
        return message_factory.MessageFactory(pool).GetPrototype(descriptor)
    return GetMessageClass(descriptor)


def _build():
    pool = descriptor_pool.DescriptorPool()
    pool.Add(file_descriptor())
    return {name: _message_class(pool, name) for name in SCHEMA}


_CLASSES = None


def message_classes():
    """{'Frame': cls, 'Laser': cls, ...}: built once per process."""
    global _CLASSES
    if _CLASSES is None:
        _CLASSES = _build()
    return _CLASSES


def parse_frame(data):
    return message_classes()["Frame"].FromString(data)
