"""Calibration devices: rigid sets of coils, registered once."""
