"""Synthetic ray-cast LiDAR scenes for demos and tests."""
from .scene import make_scene, sample_objects
from .writers import write_folder, write_waymo_processed

__all__ = ["make_scene", "sample_objects", "write_folder", "write_waymo_processed"]
