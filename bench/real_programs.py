"""The phantom reconstructed by the real programs (the image as the measure of correction): yrt-pet and CASToR,
built from source outside the repository (docs/reconstruction-programs.md says how). By hand, not in CI: it needs
both programs, and it takes minutes. Prints a few lines, then ONE JSON object as the last line.

    .venv/bin/python bench/real_programs.py --yrtpet-bin DIR --castor-bin DIR --castor-config DIR \\
        [--seconds 60] [--events 1000000] [--work DIR] [--recordings DIR] [--motions walk,steps]

For each motion (walk, steps) it

1. records the emulated rig on loopback: `stringpose emulator` (its scanner on: its own clock, 100 ppm fast, 2 % of
   the sync tags lost) and `stringpose core` (the published calibration, homed with the emulator's true offsets,
   sync out on), the motion chosen with `stringpose emulator motion walk|steps`, `stringpose record --duration`,
   then `stringpose sync` (the recording's valid fraction and gaps come from `stringpose export`'s report);
   ``--recordings DIR`` takes ``DIR/<motion>.sprec`` (+ ``.sync.json``) made earlier instead;
2. simulates list mode with the phantom (``stringpose.phantom``: five point sources fixed in the head, the
   cylindrical scanner of 150 mm radius, 480 crystals x 40 rings, 2 mm pitch; seeded): the moving head placed by the
   recording's pose at each event's time, and a static acquisition with the head held at the motion's reference;
3. writes each program's input (the scanner's crystal table as its look-up table, the events in its list-mode
   format) and reconstructs with OSEM (3 iterations x 8 subsets, 2 mm voxels, 80 x 80 x 40): the static events,
   the moving events uncorrected, yrt-pet with `stringpose export --to yrt-pet` (``--lor_motion``), CASToR with
   `stringpose export --to castor` (``-g OUT.dyn -im deformationRigid:OUT.deformation.conf``), and CASToR on
   `stringpose correct`'s output when that command exists;
4. measures each image's share of counts (voxel values) within 3 mm of the true source positions (the sources
   at the motion's reference pose, scanner coordinates), and gives it as a ratio to the static image's share of
   the same program in the same run (the baseline).

A program that is not given (or not found) is skipped and named in the JSON's ``skipped``; with neither it exits
0 having done nothing else. Timings are on whatever host it runs on (say which, and how loaded).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import yaml

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

N_CRYSTALS, N_RINGS, PITCH_MM, RADIUS_MM = 480, 40, 2.0, 150.0
DIM = (80, 80, 40)  # voxels x, y, z
VOX_MM = 2.0
WITHIN_MM = 3.0
RIG = "rigreal"


def log(msg: str) -> None:
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def run(args: list[str], timeout_s: float = 3600, cwd: Path | None = None, env=None) -> subprocess.CompletedProcess:
    r = subprocess.run(
        [str(a) for a in args], capture_output=True, text=True, timeout=timeout_s, cwd=cwd or REPO, env=env
    )
    if r.returncode != 0:
        raise RuntimeError(f"{args[0]} exited {r.returncode}:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}")
    return r


def stringpose(*argv: str) -> list[str]:
    return [sys.executable, "-m", "stringpose.cli", *argv]


# ---------------------------------------------------------------------------------------------------- recording
def make_recording(motion: str, seconds: float, work: Path) -> tuple[Path, Path]:
    """One recording of the emulated rig with the head in ``motion`` (walk | steps), synced: (recording, config)."""
    from stringpose.loopback import emulated_rig

    calibration = REPO / "config" / "geometry-published-calibration.yaml"

    d = work / motion
    d.mkdir(parents=True, exist_ok=True)
    tags = d / "scanner-tags.csv"
    cfg = d / "rig.yaml"
    cfg.write_text(
        yaml.safe_dump(
            {
                "core": {"sync_out": {"enabled": True, "line": 1}},
                "emulator": {
                    "scanner": {
                        "enabled": True,
                        "offset_s": 0.0,
                        "drift_ppm": 100.0,
                        "tag_loss": 0.02,
                        "gate_output": 1,
                        "tags_file": str(tags),
                    }
                },
            }
        )
    )
    rec = d / f"{motion}.sprec"
    for p in (rec, rec.with_name(rec.name + ".sync.json")):
        p.unlink(missing_ok=True)
    # the core's first start may compile its kernels (minutes on a cold cache): each wait up to 600 s
    with emulated_rig(d, RIG, calibration=calibration, config=cfg, emulator_args=("--seed", "4"), timeout_s=600,
                      cwd=REPO) as rig:  # fmt: skip
        emu_ep, ep = rig.emulator_endpoint, rig.core_endpoint
        run(stringpose("emulator", "motion", motion, "--rig", RIG, "--zenoh-connect", emu_ep))
        time.sleep(1.0)
        # the scanner's acquisition starts after the recording did (as at the rig): the tags it logged before are
        # not part of this acquisition (the core drives the code from its start, seconds before the recording)
        n_before = len(tags.read_text().splitlines())
        run(stringpose("record", str(rec), "--zenoh-connect", ep, "--rig", RIG, "--duration", str(seconds), "--quiet"),
            timeout_s=seconds + 120)  # fmt: skip
    lines = tags.read_text().splitlines()
    acquisition = d / "scanner-tags-acquisition.csv"
    acquisition.write_text("\n".join([lines[0], *lines[n_before + 25 :]]) + "\n")  # header, then ~1 s in
    run(stringpose("sync", str(rec), "--tags", str(acquisition), "--config", str(cfg)))
    return rec, cfg


def synthetic_recording(motion: str, seconds: float, work: Path) -> tuple[Path, Path]:
    """A recording written with the recorder's own writer (tests/support/recordings.py), every sample valid, the
    head moved by the emulator's own motion model (emulator/motion.py WalkMotion / StepsMotion, defaults): what a
    recording of the emulated rig holds on a quiet host, without the host. Board clock only (no scanner)."""
    from tests.support.recordings import write_recording

    from stringpose.emulator.motion import StepsMotion, WalkMotion

    m = WalkMotion() if motion == "walk" else StepsMotion()
    d = work / motion
    d.mkdir(parents=True, exist_ok=True)
    rec = d / f"{motion}.sprec"
    rec.unlink(missing_ok=True)

    def pose(t_s: float):
        o = m.offset_at(t_s)
        return list(o[:3]), list(o[3:])

    write_recording(rec, int(seconds * 1000), motion=pose)
    cfg = d / f"{motion}.yaml"
    cfg.write_text("{}\n")
    return rec, cfg


BOARD_CLOCK: list[str] = []  # ["--board-clock"] for synthetic recordings (no scanner, no sync mapping)


def export(rec: Path, cfg: Path, fmt: str, out: Path) -> dict:
    r = run(stringpose("export", str(rec), "--to", fmt, "-o", str(out), "--config", str(cfg), "--force", *BOARD_CLOCK))
    return json.loads(r.stdout)


# ---------------------------------------------------------------------------------------------------- phantom
def simulate(rec: Path, n_events: int):
    from stringpose.export.options import ExportOptions
    from stringpose.export.samples import read_samples
    from stringpose.phantom import (
        DEFAULT_SOURCES_MM,
        build_scanner,
        reference_points,
        static_pose,
        track_from_recording,
        track_pose,
    )
    from stringpose.phantom import simulate as sim
    from stringpose.sync.mapping import read_mapping, sidecar_path

    if BOARD_CLOCK:
        track = track_from_recording(rec, ExportOptions(allow_board_clock=True))
    else:
        header = read_samples(rec)[0].header
        mapping = read_mapping(sidecar_path(rec), header)
        track = track_from_recording(rec, ExportOptions(mapping=mapping))
    scanner = build_scanner(RADIUS_MM, N_CRYSTALS, N_RINGS, PITCH_MM)
    t0 = max(0.0, float(track.t_ms[0]))
    t1 = float(track.t_ms[-1])
    moving = sim(scanner, track_pose(track), DEFAULT_SOURCES_MM, t0, t1, n_events, seed=11)
    still = sim(scanner, static_pose(track.reference), DEFAULT_SOURCES_MM, t0, t1, n_events, seed=12)
    truth = reference_points(track.reference, DEFAULT_SOURCES_MM)
    return scanner, track, moving, still, truth, (t0, t1)


def lut_rows(scanner) -> np.ndarray:
    """(n, 6) float32: crystal centre, and its outward unit normal (radial), as both programs' look-up tables."""
    p = scanner.positions_mm
    nrm = np.zeros_like(p)
    r = np.hypot(p[:, 0], p[:, 1])
    nrm[:, 0], nrm[:, 1] = p[:, 0] / r, p[:, 1] / r
    return np.hstack([p, nrm]).astype("<f4")


def voxel_centres() -> np.ndarray:
    """(nz, ny, nx, 3) centres (mm) of the common grid, centred on the scanner's origin (both programs' rule)."""
    ax = [(np.arange(n) - (n - 1) / 2) * VOX_MM for n in DIM]
    z, y, x = np.meshgrid(ax[2], ax[1], ax[0], indexing="ij")
    return np.stack([x, y, z], axis=-1)


def share_within(img: np.ndarray, truth: np.ndarray, radius_mm: float = WITHIN_MM) -> float:
    """The share of the image's counts (non-negative voxel values) within ``radius_mm`` of any true source."""
    c = voxel_centres()
    near = np.zeros(img.shape, dtype=bool)
    for s in truth:
        near |= np.linalg.norm(c - s, axis=-1) <= radius_mm
    v = np.clip(img, 0, None)
    total = float(v.sum())
    return float(v[near].sum() / total) if total > 0 else float("nan")


# ---------------------------------------------------------------------------------------------------- yrt-pet
def yrt_inputs(d: Path, scanner) -> tuple[Path, Path]:
    d.mkdir(parents=True, exist_ok=True)
    lut_rows(scanner).tofile(d / "phantom.lut")
    (d / "phantom.json").write_text(
        json.dumps(
            {
                "VERSION": 3.2,
                "scannerName": "stringpose-phantom",
                "detCoord": "phantom.lut",
                "axialFOV": N_RINGS * PITCH_MM,
                "crystalSize_trans": 2 * math.pi * RADIUS_MM / N_CRYSTALS,
                "crystalSize_z": PITCH_MM,
                "crystalDepth": 1.0,
                "scannerRadius": RADIUS_MM,
                "detsPerRing": N_CRYSTALS,
                "numRings": N_RINGS,
                "numDOI": 1,
                "maxRingDiff": N_RINGS - 1,
                "minAngDiff": 2,
                "detsPerBlock": 1,
            },
            indent=1,
        )
    )
    (d / "image.json").write_text(
        json.dumps(
            {"VERSION": 1.0, "nx": DIM[0], "ny": DIM[1], "nz": DIM[2], "nt": 1, "vx": VOX_MM, "vy": VOX_MM,
             "vz": VOX_MM, "off_x": 0.0, "off_y": 0.0, "off_z": 0.0}
        )
    )  # fmt: skip
    return d / "phantom.json", d / "image.json"


def yrt_listmode(path: Path, ev) -> Path:
    """yrt-pet's ListModeLUT: per event uint32 ms, uint32 detector 1, uint32 detector 2 (little-endian)."""
    rec = np.zeros(len(ev), dtype=[("t", "<u4"), ("d1", "<u4"), ("d2", "<u4")])
    rec["t"] = np.floor(ev.t_ms).astype(np.uint32)
    rec["d1"], rec["d2"] = ev.c1, ev.c2
    rec.tofile(path)
    return path


def read_nifti(path: Path) -> np.ndarray:
    """A NIfTI-1 single file (float32/float64) -> (nz, ny, nx)."""
    raw = path.read_bytes()
    dims = struct.unpack_from("<8h", raw, 40)
    dtype = {16: "<f4", 64: "<f8"}[struct.unpack_from("<h", raw, 70)[0]]
    off = int(struct.unpack_from("<f", raw, 108)[0])
    slope, inter = struct.unpack_from("<2f", raw, 112)
    nx, ny, nz = dims[1], dims[2], dims[3]
    a = np.frombuffer(raw, dtype=dtype, count=nx * ny * nz, offset=off).reshape(nz, ny, nx).astype(np.float64)
    return a * (slope if slope not in (0.0,) and math.isfinite(slope) else 1.0) + (inter if math.isfinite(inter) else 0)


def yrt_recon(bindir: Path, d: Path, scanner_json: Path, params: Path, lm: Path, out: Path, sens: Path,
              motion: Path | None = None) -> np.ndarray:  # fmt: skip
    exe = bindir / "yrtpet_reconstruct"
    args = [exe, "--scanner", scanner_json, "--input", lm, "--format", "LM", "--num_iterations", "3",
            "--num_subsets", "8", "--num_threads", "2", "--out", out]  # fmt: skip
    if sens.exists():
        args += ["--sens", sens]
        if motion is not None:
            args += ["--move_sens"]
    else:
        args += ["--params", params, "--out_sens", sens]
    if motion is not None:
        args += ["--lor_motion", motion]
    t = time.perf_counter()
    run(["nice", "-n", "10", *args], cwd=d)
    log(f"  yrt-pet {out.name}: {time.perf_counter() - t:.0f} s")
    return read_nifti(out)


# ---------------------------------------------------------------------------------------------------- CASToR
CASTOR_SCANNER = "STRINGPOSE_PHANTOM"


def castor_config(src: Path, d: Path, scanner) -> Path:
    """A copy of CASToR's config directory with the phantom scanner's .hscan + .lut in it."""
    conf = d / "castor-config"
    if conf.exists():
        shutil.rmtree(conf)
    shutil.copytree(src, conf)
    lut_rows(scanner).tofile(conf / "scanner" / f"{CASTOR_SCANNER}.lut")
    (conf / "scanner" / f"{CASTOR_SCANNER}.hscan").write_text(
        "\n".join(
            [
                "modality: PET",
                f"scanner radius: {RADIUS_MM}",
                f"number of rings in scanner: {N_RINGS}",
                f"number of elements: {N_CRYSTALS * N_RINGS}",
                "number of layers: 1",
                f"number of crystals in layer: {N_CRYSTALS * N_RINGS}",
                "crystals size depth: 1.0",
                f"crystals size transaxial: {2 * math.pi * RADIUS_MM / N_CRYSTALS:.4f}",
                f"crystals size axial: {PITCH_MM}",
                f"voxels number transaxial: {DIM[0]}",
                f"voxels number axial: {DIM[2]}",
                f"field of view transaxial: {DIM[0] * VOX_MM}",
                f"field of view axial: {DIM[2] * VOX_MM}",
                "mean depth of interaction: -1",
                "min angle difference: 0",
                "description: stringpose phantom test scanner (bench/real_programs.py)",
                "",
            ]
        )
    )
    return conf


def castor_listmode(d: Path, name: str, ev, duration_s: int) -> Path:
    """CASToR's PET list-mode datafile: ``name.cdh`` (header) + ``name.cdf`` (uint32 ms, uint32 c1, uint32 c2)."""
    rec = np.zeros(len(ev), dtype=[("t", "<u4"), ("c1", "<u4"), ("c2", "<u4")])
    rec["t"] = np.floor(ev.t_ms).astype(np.uint32)
    rec["c1"], rec["c2"] = ev.c1, ev.c2
    rec.tofile(d / f"{name}.cdf")
    (d / f"{name}.cdh").write_text(
        "\n".join(
            [
                f"Data filename: {name}.cdf",
                f"Number of events: {len(ev)}",
                "Data mode: list-mode",
                "Data type: PET",
                "Start time (s): 0",
                f"Duration (s): {duration_s}",
                f"Scanner name: {CASTOR_SCANNER}",
                "Maximum number of lines per event: 1",
                "Calibration factor: 1",
                "Isotope: unknown",
                "",
            ]
        )
    )
    return d / f"{name}.cdh"


def read_interfile(hdr: Path) -> np.ndarray:
    keys = {}
    for line in hdr.read_text(errors="replace").splitlines():
        if ":=" in line:
            k, v = line.split(":=", 1)
            keys[k.strip().lstrip("!").lower()] = v.strip()
    n = [int(keys[f"matrix size [{i}]"]) for i in (1, 2, 3)]
    data = hdr.with_name(Path(keys["name of data file"]).name)
    order = "<" if keys.get("imagedata byte order", "LITTLEENDIAN").upper().startswith("LITTLE") else ">"
    dtype = f"{order}f{int(keys.get('number of bytes per pixel', '4'))}"  # CASToR's FLTNB: 4 or 8 bytes
    return np.fromfile(data, dtype=dtype, count=n[0] * n[1] * n[2]).reshape(n[2], n[1], n[0]).astype(np.float64)


def castor_recon(bindir: Path, conf: Path, d: Path, cdh: Path, name: str, motion: tuple[Path, Path] | None = None,
                 sens: Path | None = None) -> np.ndarray:  # fmt: skip
    """OSEM 3 x 8 of ``cdh``. ``sens``: a sensitivity image computed earlier (else CASToR computes its own first;
    with ``motion``, deformed by the motion)."""
    out = d / name
    args = [bindir / "castor-recon", "-df", cdh, "-opti", "MLEM", "-it", "3:8", "-proj", "incrementalSiddon",
            "-dim", f"{DIM[0]},{DIM[1]},{DIM[2]}", "-vox", f"{VOX_MM},{VOX_MM},{VOX_MM}", "-dout", out,
            "-conf", conf, "-th", "2", "-vb", "1"]  # fmt: skip
    if motion is not None:
        dyn, rigid = motion
        args += ["-g", dyn, "-im", f"deformationRigid:{rigid}"]
    if sens is not None and sens.exists():
        args += ["-sens", sens]
    t = time.perf_counter()
    run(["nice", "-n", "10", *args], cwd=d)
    log(f"  CASToR {name}: {time.perf_counter() - t:.0f} s")
    return read_interfile(out / f"{name}_it3.hdr")


# ---------------------------------------------------------------------------------------------------- one motion
def one_motion(motion: str, a: argparse.Namespace, work: Path, programs: dict) -> dict:
    if a.recordings:
        base = Path(a.recordings)
        rec = base / motion / f"{motion}.sprec" if (base / motion).is_dir() else base / f"{motion}.sprec"
        cfg = rec.with_name(f"{motion}.yaml")
        if not cfg.exists():
            cfg = work / "default.yaml"
            cfg.write_text("{}\n")
    else:
        if a.synthetic:
            log(f"{motion}: a synthetic recording of {a.seconds:g} s (the emulator's motion model, all valid)")
            rec, cfg = synthetic_recording(motion, a.seconds, work)
        else:
            log(f"{motion}: recording {a.seconds:g} s of the emulated rig")
            rec, cfg = make_recording(motion, a.seconds, work)
    d = work / motion
    d.mkdir(parents=True, exist_ok=True)
    rep_yrt = export(rec, cfg, "yrt-pet", d / "motion.yrt.csv")
    rep_castor = export(rec, cfg, "castor", d / "motion")
    out: dict = {
        "recording": str(rec),
        "samples": rep_yrt["samples"],
        "valid_fraction": rep_yrt["valid_samples"] / max(rep_yrt["samples"], 1),
        "gaps": len(rep_yrt["gaps"]),
        "gap_ms_total": round(sum(g["stop_ms"] - g["start_ms"] for g in rep_yrt["gaps"]), 1),
        "gap_ms_max": round(max([g["stop_ms"] - g["start_ms"] for g in rep_yrt["gaps"]] or [0.0]), 1),
        "gap_reasons": sorted({g["reason"] for g in rep_yrt["gaps"]}),
        "yrt_motion_lines": len((d / "motion.yrt.csv").read_text().splitlines()),
        "castor_triggers": rep_castor.get("frames"),
        "unsynced_samples": rep_yrt.get("unsynced_samples", 0),
    }
    log(f"{motion}: {out['samples']} samples, valid {out['valid_fraction']:.4f}, {out['gaps']} gaps")
    scanner, track, moving, still, truth, (t0, t1) = simulate(rec, a.events)
    out["events"] = len(moving)
    out["span_s"] = round((t1 - t0) / 1000, 1)
    # the lines themselves, before any program (the phantom's own measure, 3 mm)
    from stringpose.phantom import share_within as lines_within

    out["lines_within_3mm"] = {
        "static": lines_within(*scanner.endpoints(still.c1, still.c2), truth, WITHIN_MM),
        "uncorrected": lines_within(*scanner.endpoints(moving.c1, moving.c2), truth, WITHIN_MM),
    }
    res: dict = {}
    if "yrt-pet" in programs:
        y = d / "yrt-pet"
        sj, params = yrt_inputs(y, scanner)
        sens = work / "yrt-pet-sensitivity.nii"  # the scanner's and the grid's only: computed once, reused
        still_lm = yrt_listmode(y / "static.lmDat", still)
        moving_lm = yrt_listmode(y / "moving.lmDat", moving)
        b = programs["yrt-pet"]
        s_static = share_within(yrt_recon(b, y, sj, params, still_lm, y / "static.nii", sens), truth)
        s_unc = share_within(yrt_recon(b, y, sj, params, moving_lm, y / "uncorrected.nii", sens), truth)
        s_cor = share_within(
            yrt_recon(b, y, sj, params, moving_lm, y / "corrected.nii", sens, motion=d / "motion.yrt.csv"), truth
        )
        res["yrt-pet"] = {"static_share": s_static, "uncorrected": s_unc / s_static, "export": s_cor / s_static}
    if "castor" in programs:
        c = d / "castor"
        c.mkdir(parents=True, exist_ok=True)
        conf = castor_config(Path(a.castor_config), c, scanner)
        dur = int(math.ceil(t1 / 1000.0)) + 1
        b = programs["castor"]
        still_cdh = castor_listmode(c, "static", still, dur)
        # the motion-free runs' sensitivity depends on the scanner and the grid only: computed by the first static
        # run, kept in the work directory, reused
        shared = work / "castor-sensitivity"
        sens = shared / "static_sensitivity.hdr"
        s_static = share_within(castor_recon(b, conf, c, still_cdh, "static", sens=sens), truth)
        if not sens.exists():
            shared.mkdir(parents=True, exist_ok=True)
            for f in (c / "static").glob("static_sensitivity.*"):
                shutil.copy(f, shared / f.name)
        moving_cdh = castor_listmode(c, "moving", moving, dur)
        s_unc = share_within(castor_recon(b, conf, c, moving_cdh, "uncorrected", sens=sens), truth)
        s_trig = share_within(
            castor_recon(b, conf, c, moving_cdh, "triggers", motion=(d / "motion.dyn", d / "motion.deformation.conf"),
                         sens=sens if a.castor_reuse_sensitivity else None),
            truth,
        )  # fmt: skip
        entry = {
            "static_share": s_static,
            "uncorrected": s_unc / s_static,
            "export_triggers": s_trig / s_static,
            "triggers_sensitivity": "static (reused)" if a.castor_reuse_sensitivity else "CASToR's own",
        }
        corrected, creport = correct_output(rec, cfg, moving, c, conf, dur)
        if corrected is None:
            entry["correct"] = None
            entry["correct_note"] = "stringpose correct is not available on this branch"
        else:
            entry["correct_report"] = {k: v for k, v in creport.items() if k != "frames"}
            entry["correct"] = (
                share_within(castor_recon(b, conf, c, corrected, "corrected", sens=sens), truth) / s_static
            )
        res["castor"] = entry
    out["programs"] = res
    return out


def correct_output(rec: Path, cfg: Path, moving, d: Path, conf: Path, duration_s: int) -> tuple[Path | None, dict]:
    """`stringpose correct` on the moving events as CASToR list mode: (corrected .cdh, its report), or (None, {})
    when the command does not exist. Events without a pose are left out (``--invalid drop``, counted)."""
    from stringpose.cli import COMMANDS

    if "correct" not in COMMANDS:
        return None, {}
    src = castor_listmode(d, "to-correct", moving, duration_s)
    out = d / "corrected.cdh"
    r = run(stringpose("correct", str(src), "--recording", str(rec), "-o", str(out), "--config", str(cfg),
                       "--scanner", str(conf / "scanner" / f"{CASTOR_SCANNER}.hscan"), "--invalid", "drop",
                       "--force", *BOARD_CLOCK))  # fmt: skip
    try:
        report = json.loads(r.stdout)
    except ValueError:
        report = {"stdout": r.stdout[-2000:]}
    return out, report


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--yrtpet-bin", help="the directory holding yrtpet_reconstruct (default: on PATH)")
    ap.add_argument("--castor-bin", help="the directory holding castor-recon (default: on PATH)")
    ap.add_argument("--castor-config", help="CASToR's config directory (its source tree's config/); needed for CASToR")
    ap.add_argument("--seconds", type=float, default=60.0, help="length of each recording (s)")
    ap.add_argument("--events", type=int, default=1_000_000, help="detected events per acquisition")
    ap.add_argument("--motions", default="walk,steps")
    ap.add_argument("--recordings", help="a directory with <motion>.sprec (+ .sync.json, <motion>.yaml) to use")
    ap.add_argument("--work", type=Path, help="working directory (default: a new one under /tmp)")
    ap.add_argument(
        "--record-only",
        action="store_true",
        help="only make the recordings (into --work: <motion>/<motion>.sprec, for --recordings later)",
    )
    ap.add_argument(
        "--castor-reuse-sensitivity",
        action="store_true",
        help="CASToR with the triggers: the static sensitivity image rather than its own motion-deformed "
        "one (saves one sensitivity computation a motion)",
    )
    ap.add_argument(
        "--synthetic",
        action="store_true",
        help="no rig: recordings written with the recorder's writer, the emulator's motion model, every "
        "sample valid, on the board's clock (export/correct --board-clock): for a host too loaded to "
        "record the emulated rig at 1 kHz",
    )
    a = ap.parse_args()
    if a.synthetic:
        BOARD_CLOCK.append("--board-clock")
    if a.record_only:
        work = a.work or Path(os.environ.get("TMPDIR", "/tmp")) / f"stringpose-recordings-{os.getpid()}"
        out = {"bench": "real_programs", "record_only": True, "load_average_start": os.getloadavg()[0]}
        for motion in a.motions.split(","):
            rec, cfg = make_recording(motion, a.seconds, work)
            shutil.copy(cfg, rec.with_name(f"{motion}.yaml"))
            rep = export(rec, cfg, "csv", rec.with_suffix(".csv"))
            out[motion] = {
                "recording": str(rec),
                "samples": rep["samples"],
                "gaps": len(rep["gaps"]),
                "valid_fraction": rep["valid_samples"] / max(rep["samples"], 1),
            }
            log(f"{motion}: {out[motion]}")
        out["load_average_end"] = os.getloadavg()[0]
        print(json.dumps(out))
        return 0

    programs: dict = {}
    skipped = []
    y = Path(a.yrtpet_bin) / "yrtpet_reconstruct" if a.yrtpet_bin else shutil.which("yrtpet_reconstruct")
    if y and Path(y).exists():
        programs["yrt-pet"] = Path(y).parent
    else:
        skipped.append("yrt-pet (no yrtpet_reconstruct: --yrtpet-bin)")
    c = Path(a.castor_bin) / "castor-recon" if a.castor_bin else shutil.which("castor-recon")
    if c and Path(c).exists() and a.castor_config and (Path(a.castor_config) / "scanner").is_dir():
        programs["castor"] = Path(c).parent
    else:
        skipped.append("castor (no castor-recon, or no --castor-config: --castor-bin, --castor-config)")
    if not programs:
        print(json.dumps({"bench": "real_programs", "skipped": skipped}))
        return 0
    work = a.work or Path(os.environ.get("TMPDIR", "/tmp")) / f"stringpose-real-programs-{os.getpid()}"
    work.mkdir(parents=True, exist_ok=True)
    log(f"work in {work}; programs {sorted(programs)}; load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cpus")
    result = {
        "bench": "real_programs",
        "skipped": skipped,
        "load_average_start": os.getloadavg()[0],
        "recordings": "synthetic (recorder's writer, emulator motion model)" if a.synthetic else "emulated rig",
    }
    for motion in a.motions.split(","):
        result[motion] = one_motion(motion, a, work, programs)
        log(f"{motion}: {json.dumps(result[motion]['programs'])}")
    result["load_average_end"] = os.getloadavg()[0]
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
