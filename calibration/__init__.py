"""Package data: the controllers' calibrations (installed as abs_hil_data.calibration; tools/datafiles.py)."""
