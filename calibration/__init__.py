"""Calibrations: loading, validating and applying them. The CLI that computes them is separate."""

from calibration.model import SortingCalibration, load_calibration, save_calibration

__all__ = ["SortingCalibration", "load_calibration", "save_calibration"]
