"""Geometry: cameras, rig calibration I/O, projection and triangulation (metres, pixels)."""

from appliance.geometry.camera import Camera, CameraGroup, triangulate_normalized

__all__ = ["Camera", "CameraGroup", "triangulate_normalized"]
