"""Package data: the SecOC TEST keys (installed as abs_hil_data.keys; tools/datafiles.py)."""
