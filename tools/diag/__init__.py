"""Diagnostics on the bench, runner side (../shared/design.md "ECU services beside the control loop"): the ISO-TP
transport on the bench's clock (`isotp`), the ECU service that serves UDS and feeds the fault memory from the
node's detections and receive checks (`ecu`), the emulated NVM file (`nvm`) and the campaign's scripted tester
(`tester`). The fault memory, the UDS handlers and the built-in tests are firmware (firmware/ecu/); the DTC
table is firmware/ecu/dtc.py and docs/diagnostics.md."""
