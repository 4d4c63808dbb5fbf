"""Camera calibration: intrinsics (ChArUco), colour (ColorChecker), light probe, flat field."""
