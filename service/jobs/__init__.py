"""The job queue: a table of calibration jobs that workers claim."""
