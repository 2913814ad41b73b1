"""MEG helmets: their channels, and which calibration version is active."""
