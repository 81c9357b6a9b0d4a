"""Package data: the bench's DBC (installed as abs_hil_data.dbc; tools/datafiles.py)."""
