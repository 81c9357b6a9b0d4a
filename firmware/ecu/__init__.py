"""ECU services beside the control loops (../shared/design.md "ECU services"): the symbol table of each ECU (the
source of its UDS data identifiers, its XCP memory map and its A2L), and the firmware side of its diagnostics
and measurement/calibration: pure steps on bytes and integers, no I/O. The transports (ISO-TP, XCP packets on
CAN) and the emulated NVM file belong to the node runner (tools/)."""
