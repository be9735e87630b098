"""calib: the seed's magnetometer EKF (faithful), the production calibrator, batch fits, calibration files."""
