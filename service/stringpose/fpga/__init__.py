"""The dVRK FPGA board: its UDP protocol (quadlets, blocks, labels), the client the core reads it through, count
unwrapping, index pulses and the reset sentinel (the read's types: ``types.py``; the Protocol: ``board.py``)."""
