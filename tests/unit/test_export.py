"""Export for image reconstruction: every format written and read back (PETSIRD with its own reader,
the text formats with independent parsers here), motion frames and gaps, damaged and truncated recordings."""

from __future__ import annotations

import csv
import math
import re

import numpy as np
import petsird
import pytest

from stringpose.export import WRITERS, writer
from stringpose.export.frames import motion_frames
from stringpose.export.options import ExportError, ExportOptions
from stringpose.export.samples import read_samples
from stringpose.export.transforms import invert
from stringpose.kinematics.rotations import matrix_from_euler_zyx, matrix_from_quat_wxyz, quat_wxyz_from_matrix
from stringpose.sync.code import SyncCode
from stringpose.sync.mapping import SyncMapping
from tests.support.recordings import walking, write_recording

N = 8000
FIRST_TICKS = 1_000_000
REG = np.array([[0.0, -1.0, 0.0, 10.0], [1.0, 0.0, 0.0, -5.0], [0.0, 0.0, 1.0, 200.0], [0, 0, 0, 1.0]])


def _mapping(header) -> SyncMapping:
    # list mode started 2.5 s before the first sample; the scanner's clock 100 ppm fast
    return SyncMapping(
        wiring="out",
        offset_ms=2500.0,
        scale=1.0001,
        ref_board_ticks=FIRST_TICKS,
        residual_p50_us=10,
        residual_p99_us=30,
        residual_max_us=40,
        residual_rms_us=12,
        n_edges=1,
        n_tags=1,
        n_matched=1,
        n_extra_tags=0,
        n_missing_tags=0,
        recording="r.sprec",
        recording_created_t_ns=header["created_t_ns"],
        code=SyncCode().as_dict(),
    )


@pytest.fixture()
def rec(tmp_path):
    p = tmp_path / "r.sprec"
    header = write_recording(p, N, invalid=((3000, 3049),), missing=((5000, 5009),), first_board_ticks=FIRST_TICKS)
    return p, _mapping(header)


def _opts(mapping, **kw):
    return ExportOptions(mapping=mapping, scanner_from_ring=REG, **kw)


def _truth_T_scanner_helmet(t_s: float) -> np.ndarray:
    pos, eul = walking(t_s)
    T = np.eye(4)
    T[:3, :3] = matrix_from_euler_zyx(np.asarray(eul))
    T[:3, 3] = pos
    return REG @ T


def _scanner_ms(seq: int) -> float:
    return 2500.0 + 1.0001 * (seq - 1)  # sample seq at board ms seq - 1 from the first


def test_registry_names_every_format():
    assert set(WRITERS) == {"csv", "castor", "yrt-pet", "petsird", "mcap"}
    with pytest.raises(KeyError, match="one of"):
        writer("dicom")


def test_csv_every_sample_with_all_timestamps(rec, tmp_path):
    path, m = rec
    r = writer("csv")(path, tmp_path / "o.csv", _opts(m))
    with open(tmp_path / "o.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == N - 10 == r.samples
    by_seq = {int(x["seq"]): x for x in rows}
    assert 5000 not in by_seq and by_seq[3000]["valid"] == "0" and by_seq[2999]["valid"] == "1"
    for seq in (1, 2999, 7777):
        x = by_seq[seq]
        assert int(x["board_ticks"]) == FIRST_TICKS + (seq - 1) * 49_152
        assert float(x["time_ms"]) == pytest.approx(_scanner_ms(seq), abs=1e-3)
        assert x["clock"] == "scanner"
        assert int(x["t_ns"]) > 0 and int(x["rx_t_ns"]) > int(x["t_ns"]) and int(x["t_mono_ns"]) > 0
        T = _truth_T_scanner_helmet((seq - 1) / 1000)
        assert [float(x[k]) for k in ("sx_mm", "sy_mm", "sz_mm")] == pytest.approx(T[:3, 3].tolist(), abs=1e-5)
    assert r.gaps and {g["reason"] for g in r.gaps} == {"invalid samples", "missing samples"}


def _check_frame_against_truth(start_ms: float, M: np.ndarray, ref: np.ndarray, opts: ExportOptions) -> None:
    """The frame's motion matches the true head pose at its start within the frame thresholds."""
    seq = round((start_ms - 2500.0) / 1.0001) + 1
    truth = _truth_T_scanner_helmet((seq - 1) / 1000) @ invert(ref)
    assert np.linalg.norm(M[:3, 3] - truth[:3, 3]) <= 2 * opts.max_mm + 0.2
    c = np.clip((np.trace(M[:3, :3] @ truth[:3, :3].T) - 1) / 2, -1, 1)
    assert math.degrees(math.acos(c)) <= 2 * opts.max_deg + 0.2


def _yrt_pet_move(vals: list[list[float]], t_ms: np.ndarray, points: np.ndarray) -> np.ndarray:
    """What yrt-pet does to a point of an event's LOR detected at list-mode time t (ms): the line k whose
    [start_k, start_k+1) holds the event's integer ms timestamp (ListMode::addLORMotion; before the first line:
    the identity, after the last: the last), then p' = R p + t (ProjectionData::getLOR)."""
    starts = np.array([v[0] for v in vals])
    stamp = np.floor(t_ms)
    k = np.searchsorted(starts, stamp, side="right") - 1
    out = points.copy()
    for i in range(len(t_ms)):
        if k[i] >= 0:
            m = np.asarray(vals[k[i]][1:13]).reshape(3, 4)
            out[i] = m[:, :3] @ points[i] + m[:, 3]
    return out


def test_yrt_pet_motion_file(rec, tmp_path):
    path, m = rec
    opts = _opts(m, max_mm=0.5, max_deg=0.5)
    r = writer("yrt-pet")(path, tmp_path / "o.yrt.csv", opts)
    vals = _read_yrt_motion((tmp_path / "o.yrt.csv").read_text())
    starts = [v[0] for v in vals]
    assert starts == sorted(starts) and len(set(starts)) == len(starts)
    assert starts[0] == pytest.approx(_scanner_ms(1), abs=0.5)  # whole ms
    assert all(0.0 <= v[13] <= 1.0 for v in vals)
    Ms = [np.vstack([np.asarray(v[1:13]).reshape(3, 4), [0, 0, 0, 1]]) for v in vals]
    assert np.allclose(Ms[0], np.eye(4), atol=1e-6)  # the first frame is the reference
    for M in Ms:
        assert np.allclose(M[:3, :3] @ M[:3, :3].T, np.eye(3), atol=1e-5)
    ref = _truth_T_scanner_helmet(0.0)
    for v, M in zip(vals, Ms, strict=True):
        if v[13] < 1.0:  # each line is the inverse of the head's motion: M^-1
            _check_frame_against_truth(v[0], invert(M), ref, opts)
    # by yrt-pet's rules, a point fixed in the head at its true place at an event's time goes back to where it
    # was at the reference: within the frame thresholds (0.5 mm, 0.5 deg at 60 mm) and the ms of the stamps
    head_pt = np.array([[60.0, 0.0, 0.0], [0.0, -60.0, 20.0]])
    seqs = np.arange(5, N - 50, 37)
    seqs = seqs[((seqs < 2990) | (seqs > 3060)) & ((seqs < 4990) | (seqs > 5020))]  # not in or next to a gap
    t_ev = np.array([_scanner_ms(int(q)) + 0.3 for q in seqs])
    for p_h in head_pt:
        at_t = np.array([(_truth_T_scanner_helmet((q - 1 + 0.3) / 1000) @ np.append(p_h, 1))[:3] for q in seqs])
        back = _yrt_pet_move(vals, t_ev, at_t)
        want = (ref @ np.append(p_h, 1))[:3]
        err = np.linalg.norm(back - want, axis=1)
        assert err.max() <= 2 * (0.5 + 60 * math.radians(0.5)) + 0.1, err.max()
        # and the matrices the first round wrote (M, not its inverse) move it the wrong way
        wrong = [[v[0], *np.asarray(invert(Mk)[:3]).reshape(-1), v[13]] for v, Mk in zip(vals, Ms, strict=True)]
        assert np.linalg.norm(_yrt_pet_move(wrong, t_ev, at_t) - want, axis=1).max() > 2 * err.max() + 1.0
    # each gap has a line at its start with error 1, and no frame spans a gap
    for g in r.gaps:
        assert any(v[0] == pytest.approx(g["start_ms"], abs=0.5) and v[13] == 1.0 for v in vals)
        assert not any(g["start_ms"] + 0.5 < v[0] < g["stop_ms"] - 0.5 for v in vals)


def _read_yrt_motion(text: str) -> list[list[float]]:
    """yrt-pet's motion file, read by the rules of its reader (LORMotion::readFromFile, yrt-pet v2.0.4): per
    non-empty line an unsigned integer timestamp (ms), then 12 floats and the error, separated by commas or
    spaces, nothing after. A line its reader would skip fails here."""
    out = []
    for n, line in enumerate(text.splitlines(), 1):
        if not line:
            continue
        m = re.fullmatch(r"(\d+)((?:[ ,]+[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?){13})\s*", line)
        assert m is not None, f"line {n} is not a yrt-pet motion record: {line!r}"
        t = int(m.group(1))
        assert t < 2**32, f"line {n}: timestamp beyond uint32"
        rest = [float(v) for v in re.split(r"[ ,]+", m.group(2).strip(" ,"))]
        assert len(rest) == 13
        out.append([float(t), *rest])
    return out


def test_the_yrt_motion_parser_refuses_what_yrt_pet_skips():
    good = "2500," + ",".join(["1.0"] * 12) + ",0.5"
    assert _read_yrt_motion(good)[0][0] == 2500.0
    for bad in ("2500.000," + ",".join(["1.0"] * 12) + ",0.5", "-3," + ",".join(["1.0"] * 12) + ",0.5",
                "2500," + ",".join(["1.0"] * 12), "2500," + ",".join(["1.0"] * 14)):  # fmt: skip
        with pytest.raises(AssertionError):
            _read_yrt_motion(bad)


def test_castor_files(rec, tmp_path):
    path, m = rec
    opts = _opts(m, max_mm=0.5, max_deg=0.5)
    r = writer("castor")(path, tmp_path / "o", opts)
    dyn = dict(ln.split(":", 1) for ln in (tmp_path / "o.dyn").read_text().splitlines() if not ln.startswith("#"))
    n = int(dyn["nb_motion_triggers"])
    triggers = [t.strip() for t in dyn["timestamp_motion_triggers"].split(",")]
    assert all(t.isdigit() for t in triggers)  # whole seconds: CASToR reads them as integers
    secs = [int(t) for t in triggers]
    assert secs[0] == 0 and secs == sorted(secs) and len(secs) == n == r.frames
    conv, mode, F = _read_castor_rigid((tmp_path / "o.deformation.conf").read_text(), n)
    assert conv == "ZYX" and mode == 0
    assert not (tmp_path / "o.rigid.txt").exists()
    assert set(dyn) == {"nb_motion_triggers", "timestamp_motion_triggers"}  # the keys CASToR reads, no others
    text = (tmp_path / "o.dyn").read_text() + (tmp_path / "o.deformation.conf").read_text()
    assert "-g o.dyn -im deformationRigid:o.deformation.conf" in text and "-rm" not in text

    # CASToR deforms the reference image by pulling through F: image_n(x) = image_ref(F x). For the head's motion
    # over second s, image_n(x) = image_ref(M^-1 x): F is the inverse of the head's mean pose over its second
    # (every valid sample with s <= t < s + 1 on the scanner's clock), computed here independently
    def second_mean(sec: int) -> np.ndarray:
        seqs = [q for q in range(1, N + 1) if 1000 * sec <= _scanner_ms(q) < 1000 * (sec + 1)
                and not 3000 <= q <= 3049 and not 5000 <= q <= 5009]  # fmt: skip
        Ts = np.stack([_truth_T_scanner_helmet((q - 1) / 1000) for q in seqs])
        q = quat_wxyz_from_matrix(Ts[:, :3, :3])
        q *= np.where(q @ q[0] < 0, -1.0, 1.0)[:, None]
        Tm = np.eye(4)
        Tm[:3, :3] = matrix_from_quat_wxyz(q.mean(axis=0) / np.linalg.norm(q.mean(axis=0)))
        Tm[:3, 3] = Ts[:, :3, 3].mean(axis=0)
        return Tm

    first_s = int(_scanner_ms(1) // 1000)  # trigger 0 s holds the first second with samples (2 s here)
    means = [second_mean(first_s if s == 0 else s) for s in secs]
    M = [invert(Fk) for Fk in F]
    for k in range(len(secs)):
        assert np.allclose(F[k][:3, :3] @ F[k][:3, :3].T, np.eye(3), atol=1e-9) and secs[k] < 20
        rel, want = M[k] @ invert(M[0]), means[k] @ invert(means[0])  # free of the reference
        assert np.linalg.norm(rel[:3, 3] - want[:3, 3]) < 2e-3
        assert np.allclose(rel[:3, :3], want[:3, :3], atol=1e-5)
    # the reference is every format's: the first motion frame (within its thresholds of the first sample)
    ref = _truth_T_scanner_helmet(0.0)
    assert np.linalg.norm((means[0] @ invert(ref))[:3, 3] - M[0][:3, 3]) <= opts.max_mm + 0.05


def _read_castor_rigid(text: str, n: int) -> tuple[str, int, list[np.ndarray]]:
    """A rigid deformation configuration, read by the rules of CASToR 3.1.1's iDeformationRigid: the optional
    ``Rotation_convention`` (three of x/y/z, default XYZ) and ``Transformation_mode`` (0 or 1, default 1 in its
    code), and after ``Transformation_parameters:`` ``n`` lines of six comma-separated numbers; each line's
    matrix F = T(-t) R_a(rA) R_b(rB) R_c(rC) (active rotations about the convention's axes, radians from
    degrees). Mode 1 chains the lines (F_k = F_k F_(k-1)); returned as given when 0."""
    lines = [ln.strip() for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    keys = {ln.split(":", 1)[0].strip(): ln.split(":", 1)[1].strip() for ln in lines if ":" in ln}
    conv = keys.get("Rotation_convention", "XYZ")
    mode = int(keys.get("Transformation_mode", "1"))
    assert re.fullmatch(r"[XYZxyz]{3}", conv) and mode in (0, 1)
    i = [k for k, ln in enumerate(lines) if ln.startswith("Transformation_parameters:")]
    assert len(i) == 1, "one Transformation_parameters key"
    rows = [[float(v) for v in ln.split(",")] for ln in lines[i[0] + 1 : i[0] + 1 + n]]
    assert len(rows) == n and all(len(r) == 6 for r in rows)

    def rot(axis, a):
        c, s_ = math.cos(a), math.sin(a)
        return {"X": np.array([[1, 0, 0], [0, c, -s_], [0, s_, c]]),
                "Y": np.array([[c, 0, s_], [0, 1, 0], [-s_, 0, c]]),
                "Z": np.array([[c, -s_, 0], [s_, c, 0], [0, 0, 1]])}[axis.upper()]  # fmt: skip

    out = []
    for tx, ty, tz, ra, rb, rc in rows:
        F = np.eye(4)
        F[:3, :3] = rot(conv[0], math.radians(ra)) @ rot(conv[1], math.radians(rb)) @ rot(conv[2], math.radians(rc))
        T = np.eye(4)
        T[:3, 3] = [-tx, -ty, -tz]
        F = T @ F
        out.append(F if mode == 0 or not out else F @ out[-1])
    return conv, mode, out


def test_petsird_read_back_with_its_reader(rec, tmp_path):
    path, m = rec
    opts = _opts(m, max_mm=0.5, max_deg=0.5, petsird_module_types=2)
    r = writer("petsird")(path, tmp_path / "o.petsird", opts)
    with petsird.BinaryPETSIRDReader(str(tmp_path / "o.petsird")) as reader:
        header = reader.read_header()
        blocks = list(reader.read_time_blocks())
    assert header.scanner.model_name == "stringpose motion stream"
    assert len(blocks) == r.frames > 10
    gm = [b.value for b in blocks if isinstance(b, petsird.TimeBlock.GantryMovementTimeBlock)]
    assert len(gm) == len(blocks)
    starts = [g.time_interval.start for g in gm]
    assert starts == sorted(starts) and starts[0] == round(_scanner_ms(1))
    ref = _truth_T_scanner_helmet(0.0)
    for g in gm:
        assert g.time_interval.stop >= g.time_interval.start
        assert len(g.transforms) == 2
        G = np.vstack([g.transforms[0].matrix.astype(np.float64), [0, 0, 0, 1]])
        _check_frame_against_truth(g.time_interval.start, invert(G), ref, opts)  # the ring relative to the head
    for gap in r.gaps:
        assert not any(gap["start_ms"] + 1 < g.time_interval.start < gap["stop_ms"] - 1 for g in gm)


def test_no_mapping_is_refused_unless_board_clock(rec, tmp_path):
    path, _ = rec
    with pytest.raises(ExportError, match="stringpose sync"):
        writer("yrt-pet")(path, tmp_path / "x.csv", ExportOptions())
    assert not (tmp_path / "x.csv").exists()
    r = writer("csv")(path, tmp_path / "x.csv", ExportOptions(allow_board_clock=True))
    assert r.clock == "board"


def test_existing_output_is_not_overwritten(rec, tmp_path):
    path, m = rec
    (tmp_path / "o.csv").write_text("keep")
    with pytest.raises(ExportError, match="exists"):
        writer("csv")(path, tmp_path / "o.csv", _opts(m))
    assert (tmp_path / "o.csv").read_text() == "keep"


def test_damaged_and_truncated_recordings_export_what_is_intact(rec, tmp_path):
    path, m = rec
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid : mid + 700] = b"\xff" * 700  # a few frames destroyed in the middle
    cut = bytes(data[: len(data) - 260])  # and the end torn off mid-frame (trailer gone)
    bad = tmp_path / "bad.sprec"
    bad.write_bytes(cut)
    s, rep = read_samples(bad)
    assert rep.damaged and rep.damaged[0][0] <= mid < rep.damaged[0][1]
    assert rep.truncated_bytes > 0 and not rep.complete
    assert N - 10 - 10 < len(s) < N - 10
    assert any("damaged" in p for p in rep.problems()) and any("torn" in p for p in rep.problems())
    r = writer("csv")(bad, tmp_path / "bad.csv", _opts(m))
    assert r.read["damaged"] and r.read["truncated_bytes"] and r.samples == len(s)
    # the missing samples are a gap, never bridged
    assert any("missing" in g["reason"] for g in r.gaps if g["start_ms"] > 5100)


def test_frames_cut_at_threshold_and_never_bridge_gaps():
    n = 3000
    t = np.arange(n, dtype=np.float64)
    seq = np.arange(1, n + 1)
    valid = np.ones(n, bool)
    valid[1000:1100] = False
    T = np.repeat(np.eye(4)[None], n, axis=0)
    T[:, 0, 3] = np.linspace(0, 6.0, n)  # 6 mm drift in x over 3 s
    frames, gaps = motion_frames(t, seq, valid, T, max_mm=1.0, max_deg=1.0)
    assert len(gaps) == 1 and gaps[0].invalid_samples == 100 and gaps[0].first_seq == 1001
    for f in frames:
        i0, i1 = f.first_seq - 1, f.last_seq - 1
        assert not (i0 < 1000 <= i1)  # no frame across the gap
        assert np.abs(T[i0 : i1 + 1, 0, 3] - T[i0, 0, 3]).max() <= 1.0
        assert f.T[0, 3] == pytest.approx(T[i0 : i1 + 1, 0, 3].mean())
    assert 6 <= len(frames) <= 9
    with pytest.raises(ValueError):
        motion_frames(t, seq, valid, T, max_mm=0.0)


def _rot_z(deg):
    T = np.eye(4)
    T[:3, :3] = matrix_from_euler_zyx(np.array([math.radians(deg), 0.0, 0.0]))
    return T


def test_frames_on_the_combined_eps_threshold():
    from stringpose.calibration.metrics import combined_error_mm

    n = 3000
    t = np.arange(n, dtype=np.float64)
    seq = np.arange(1, n + 1)
    valid = np.ones(n, bool)
    # the head turns 3 deg about z and moves 1.5 mm along y over 3 s
    T = np.stack([_rot_z(a) for a in np.linspace(0.0, 3.0, n)])
    T[:, 1, 3] = np.linspace(0.0, 1.5, n)
    eps_max = 0.8

    def eps(i, j):  # the paper's eps of the motion from sample i to sample j, computed here on its own
        d = float(np.linalg.norm(T[j, :3, 3] - T[i, :3, 3]))
        R = T[i, :3, :3].T @ T[j, :3, :3]
        ang = math.acos(min(1.0, (np.trace(R) - 1) / 2))
        return combined_error_mm(d, ang, 100.0)

    frames, gaps = motion_frames(t, seq, valid, T, max_eps_mm=eps_max)
    assert not gaps and sum(f.n_samples for f in frames) == n
    for f, nxt in zip(frames, frames[1:], strict=False):
        i0, i1 = f.first_seq - 1, f.last_seq - 1
        assert max(eps(i0, i) for i in range(i0, i1 + 1)) <= eps_max + 1e-9  # every sample within eps
        assert eps(i0, nxt.first_seq - 1) > eps_max  # and the next frame starts where it was exceeded
    # 3 deg at a 100 mm lever is ~5.2 mm, plus 1.5 mm: about 8 frames of 0.8 mm; mm/deg (1, 1) makes 3-4
    assert 7 <= len(frames) <= 10
    assert len(motion_frames(t, seq, valid, T, max_mm=1.0, max_deg=1.0)[0]) <= 4
    with pytest.raises(ValueError):
        motion_frames(t, seq, valid, T, max_eps_mm=0.0)


def test_export_frames_eps_option(tmp_path, capsys):
    from stringpose.cli import main as cli

    rec = tmp_path / "r.sprec"
    write_recording(rec, 4000)
    out = tmp_path / "o.csv"
    assert cli(["export", str(rec), "--to", "yrt-pet", "--board-clock", "--frames", "eps=0.3", "-o", str(out)]) == 0
    rep_eps = capsys.readouterr().out
    assert cli(["export", str(rec), "--to", "yrt-pet", "--board-clock", "--frames", "eps=3", "-o", str(out),
                "--force"]) == 0  # fmt: skip
    rep_wide = capsys.readouterr().out
    import json

    n_eps = json.loads(rep_eps)["frames"]
    n_wide = json.loads(rep_wide)["frames"]
    assert n_eps > n_wide >= 1
    errors = [float(ln.split(",")[-1]) for ln in out.read_text().splitlines()]
    assert all(0.0 <= e <= 1.0 for e in errors)
    for bad in ("eps=0", "eps=x", "eps=-1"):
        assert cli(["export", str(rec), "--to", "csv", "--board-clock", "--frames", bad, "-o",
                    str(tmp_path / "p.csv")]) == 2  # fmt: skip
        assert "eps" in capsys.readouterr().err
    assert not (tmp_path / "p.csv").exists()


def test_castor_parameters_rebuild_the_inverse_motion_as_castor_reads_them():
    from stringpose.export.castor import castor_rigid_parameters

    M = np.eye(4)
    M[:3, :3] = matrix_from_euler_zyx(np.radians([7.0, -3.0, 2.0]))
    M[:3, 3] = [1.5, -0.7, 2.2]
    p = castor_rigid_parameters(M)
    conf = "Rotation_convention: ZYX\nTransformation_mode: 0\nTransformation_parameters:\n"
    conf += "0,0,0,0,0,0\n" + ",".join(f"{v:.9f}" for v in p) + "\n"
    _, _, F = _read_castor_rigid(conf, 2)
    assert np.allclose(F[1] @ M, np.eye(4), atol=1e-7)  # F = M^-1
    # CASToR's code default (mode 1 chains the lines) would read the same lines as another motion
    _, _, chained = _read_castor_rigid(conf.replace("Transformation_mode: 0\n", ""), 2)
    assert np.allclose(chained[1], F[1])  # (after a zero first line the chain is the same; with more it is not)
    conf3 = conf + ",".join(f"{v:.9f}" for v in p) + "\n"
    _, _, F3 = _read_castor_rigid(conf3.replace("Transformation_mode: 0\n", ""), 3)
    assert not np.allclose(F3[2] @ M, np.eye(4), atol=1e-3)
