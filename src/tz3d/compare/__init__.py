"""Model versus measurements: predictions, metrics, where-it-fails, diagnosis, calibration."""
