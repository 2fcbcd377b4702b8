"""Subject calibration: segment scale factors, marker registration and poses, estimated jointly."""
