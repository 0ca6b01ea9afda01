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


def _no_inputs(t_ns: int) -> int:
    return 0


class DigitalIO:
    def __init__(self) -> None:
        self._out_bits = 0  # 1 = pin high
        self.edge_listeners: list[Callable[[int, int, bool], None]] = []  # (t_ns, line, level)
        self._inputs: Callable[[int], int] = _no_inputs
        self._outputs_word = 0xF << 12  # the outputs' part of the DIGIN word (inverted), kept with out_bits
        self.writes = 0

    @property
    def out_bits(self) -> int:
        return self._out_bits

    @out_bits.setter
    def out_bits(self, bits: int) -> None:
        self._out_bits = bits
        self._outputs_word = (~bits & 0xF) << 12

    @property
    def inputs(self) -> Callable[[int], int]:
        """The four home-input bits at a board time (nothing wired: always 0)."""
        return self._inputs

    @inputs.setter
    def inputs(self, fn: Callable[[int], int]) -> None:
        self._inputs = fn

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
        """The DIGIN word at board time ``t_ns`` (every block read asks: nothing wired to the inputs costs no call)."""
        if self._inputs is _no_inputs:
            return self._outputs_word
        return (self._inputs(t_ns) & 0xF) | self._outputs_word
