"""Calibration health: how well each camera's calibration agrees with the others, measured on
the detections of people (appliance.calibration.reprojection)."""
