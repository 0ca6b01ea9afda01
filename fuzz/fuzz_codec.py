"""atheris (libFuzzer) harness for the fpga codec's parsers.

    .venv/bin/python fuzz/fuzz_codec.py -runs=100000 [-seed=1] [-max_len=600 -len_control=0] [CORPUS_DIR]

Needs the optional extra ``fuzz`` (``pip install -e '.[fuzz]'``). Each input is either fed raw to every parser or,
mostly, XOR-ed onto a valid response/request the codec encodes, so libFuzzer reaches the deep checks. Property:
only CodecError is raised, and responses are classified exactly as the reference checker in
tests/property/fuzz_support.py (written from the protocol reference) classifies them. Any other outcome raises,
which libFuzzer reports as a crash (with the input saved under -artifact_prefix).
"""

from __future__ import annotations

import sys
from pathlib import Path

import atheris

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the repository root, for tests.property

with atheris.instrument_imports(include=["stringpose"]):
    from stringpose.fpga import codec as c

from tests.property.fuzz_support import ref_response  # noqa: E402

NBYTES = (4, 72, 240)


def _outcome(fn) -> str:
    try:
        fn()
        return "ok"
    except c.DroppedReply:
        return "dropped"
    except c.TlMismatch:
        return "tl"
    except c.CodecError:
        return "bad"


def _xor(base: bytes, mask: bytes, cut: int) -> bytes:
    out = bytearray(base)
    for i, m in enumerate(mask[: len(out)]):
        out[i] ^= m
    if cut:  # truncate (cut > 0) or extend with the rest of the mask (cut < 0)
        return bytes(out[:cut]) if cut > 0 else bytes(out) + mask[len(out):]
    return bytes(out)


def test_one_input(data: bytes) -> None:
    fdp = atheris.FuzzedDataProvider(data)
    mode = fdp.ConsumeIntInRange(0, 3)
    tl = fdp.ConsumeIntInRange(0, 63)
    node = fdp.ConsumeIntInRange(0, 63)
    nbytes = NBYTES[fdp.ConsumeIntInRange(0, len(NBYTES) - 1)]
    cut = fdp.ConsumeIntInRange(-1, 300)
    rest = fdp.ConsumeBytes(fdp.remaining_bytes())
    if mode == 0:
        datagram = rest
    elif mode == 1:
        datagram = _xor(c.encode_quadlet_response(node & 62, tl, 0x01020304), rest, cut)
    elif mode == 2:
        datagram = _xor(c.encode_block_response(node & 62, tl, bytes(i & 0xFF for i in range(nbytes))), rest, cut)
    else:
        datagram = _xor(c.encode_block_read(node, tl, 0, nbytes), rest, cut)
    for awaited in (None, nbytes):
        ref = ref_response(datagram, tl=tl, node=node, nbytes=awaited)[0]
        if awaited is None:
            got = _outcome(lambda: c.decode_quadlet_response(datagram, tl=tl, node=node))
        else:
            got = _outcome(lambda aw=awaited: c.decode_block_response(datagram, tl=tl, node=node, nbytes=aw))
        if got != ref:
            raise AssertionError(f"codec says {got}, reference says {ref} for {datagram.hex()} (tl {tl}, node "
                                 f"{node}, nbytes {awaited})")
    _outcome(lambda: c.decode_request(datagram))
    _outcome(lambda: c.Trailer.decode(datagram))
    c.response_tl(datagram)


def main() -> None:
    atheris.Setup(sys.argv, test_one_input)
    atheris.Fuzz()


if __name__ == "__main__":
    main()
