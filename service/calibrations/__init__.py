"""Calibration versions: immutable geometry documents, and activating them."""
