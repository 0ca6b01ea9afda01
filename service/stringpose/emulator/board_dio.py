"""The emulated board's digital I/O (a QLA's four outputs and four home inputs), and what is wired to them.

* Outputs: an address-6 write (``fpga.registers.dout_write_value``) sets the masked outputs; every change is an
  edge, passed to the listeners with the board time it happened (the write's arrival) -- the emulated scanner's
  gating input listens to one output.
* Inputs: ``inputs(t_ns)`` gives the four home-input bits at a board time; the emulated scanner drives its TTL into
  one of them.
* The DIGIN word (block quadlet 2, address 10): home inputs in bits 0-3, the outputs' state inverted in 12-15.
"""

from __future__ import annotations

from collections.abc import Callable

from ..fpga import registers as R


class DigitalIO:
    def __init__(self) -> None:
        self.out_bits = 0  # 1 = pin high
        self.edge_listeners: list[Callable[[int, int, bool], None]] = []  # (t_ns, line, level)
        self.inputs: Callable[[int], int] = lambda t_ns: 0
        self.writes = 0

    def write(self, value: int, t_ns: int) -> None:
        mask, levels = R.dout_from_write(value)
        self.writes += 1
        new = (self.out_bits & ~mask) | levels
        changed = new ^ self.out_bits
        self.out_bits = new
        if changed:
            for line in range(R.N_DIGITAL_OUTPUTS):
                if changed >> line & 1:
                    for fn in self.edge_listeners:
                        fn(t_ns, line, bool(new >> line & 1))

    def word(self, t_ns: int) -> int:
        return (self.inputs(t_ns) & 0xF) | ((~self.out_bits & 0xF) << 12)
