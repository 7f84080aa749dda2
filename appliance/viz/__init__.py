"""Visualisation: rerun logging of the rig, 2D detections and tracked 3D skeletons (rerun_log.py)."""
