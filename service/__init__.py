"""The megcal calibration service: uploads, a job queue, versioned geometry."""
