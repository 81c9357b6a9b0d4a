"""Package data: the shipped campaigns (installed as abs_hil_data.campaigns; tools/datafiles.py)."""
