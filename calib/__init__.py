"""Camera calibration workflow: boards, calibration, reports."""
