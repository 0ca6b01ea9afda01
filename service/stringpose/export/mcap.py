"""A recording (``stringpose record``) -> an MCAP file that opens in Foxglove and in ROS 2 tooling.

    report = write(Path("run1.sprec"), Path("run1.mcap"))                      # everything, zstd chunks
    report = write(src, out, McapOptions(profile="ros2"))                      # only the ROS 2 channels

Channels (topics under ``/stringpose/<rig>``; log and publish time = the sample's own wall clock ``t_ns``):

=========================  ============================================  ======================  ===============
topic                      schema                                        encoding                which samples
=========================  ============================================  ======================  ===============
``pose``                   geometry_msgs/msg/PoseStamped (ros2msg)       cdr                     valid
``pose_status``            diagnostic_msgs/msg/DiagnosticArray (ros2msg) cdr                     every one
``foxglove/pose``          foxglove.PoseInFrame                          protobuf                valid
``tf``                     foxglove.FrameTransforms (ring -> helmet)     protobuf                valid
``scene``                  foxglove.SceneUpdate (ring, helmet, strings)  protobuf                ``scene_hz``
``sample``                 stringpose.PoseSampleQuality (jsonschema)     json                    every one
=========================  ============================================  ======================  ===============

The ROS 2 messages are the bridge's (``interop/ros2_messages.py``), the Foxglove ones the live server's
(``interop/foxglove_messages.py``): a recording looks the same as the live rig. Memory stays bounded whatever the
recording's length: the recording is read one frame at a time and the MCAP writer keeps one chunk (``chunk_size``
bytes, compressed with zstd or lz4) plus one index entry per chunk. ``bench/mcap_export.py`` measures rate and peak
RSS for a 10-minute, 1 kHz recording.

Like every writer of the registry, :func:`write` takes the export's options and returns an ``ExportReport``: here
:class:`McapOptions` (the export's options and the MCAP's own; plain ``ExportOptions`` give the defaults, and of
them only ``overwrite`` applies: the scanner's clock and the motion frames do not, MCAP keeps every sample on its
own timestamps) and :class:`McapReport` (the report's counts and the MCAP's own).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

from stringpose_client.recording import Recording

from ..interop import foxglove_messages as fx
from ..interop.ros2_messages import POSE_TYPE, STATUS_TYPE, Ros2Messages, typestore
from .options import ExportOptions, ExportReport

PROFILES = ("foxglove+ros2", "ros2", "foxglove")
COMPRESSIONS = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


def _geometry(geometry: Any) -> Any:
    if geometry is None:
        from ..config import designed_geometry

        return designed_geometry()
    if isinstance(geometry, str | Path):
        from ..config import load_geometry

        return load_geometry(geometry)
    return geometry


@dataclass
class McapOptions(ExportOptions):
    """The MCAP's options beside the export's (``overwrite``; the rest do not apply to MCAP); checked when made.

    profile: ``foxglove+ros2`` (all channels), ``ros2`` (only ``pose`` and ``pose_status``, MCAP profile ros2, for
        ``ros2 bag``), ``foxglove`` (only the Foxglove channels)
    geometry: the rig's geometry for the scene (a Geometry or a geometry YAML path; None: the designed one)
    """

    profile: str = "foxglove+ros2"
    compression: str = "zstd"
    chunk_size: int = 1 << 20  # bytes of a chunk before compression
    scene_hz: float = 30.0  # string drawings per second of recording
    geometry: Any = None
    distro: str = "jazzy"

    def __post_init__(self) -> None:
        if self.profile not in PROFILES:
            raise ValueError(f"profile {self.profile!r}: choose one of {', '.join(PROFILES)}")
        if self.compression not in COMPRESSIONS:
            raise ValueError(f"compression {self.compression!r}: choose one of {', '.join(COMPRESSIONS)}")
        if not self.chunk_size >= 1024:
            raise ValueError(f"chunk_size must be at least 1024 bytes, got {self.chunk_size}")
        if not self.scene_hz >= 0:
            raise ValueError(f"scene_hz must be >= 0, got {self.scene_hz}")


@dataclass
class McapReport(ExportReport):
    """The export's report (``frames`` 0 and ``gaps`` empty: MCAP keeps every sample, valid or not, on its own wall
    clock ``t_ns``: ``clock`` "wall"; ``bytes``: the file's) and the MCAP's own: counts per topic (``messages``),
    what the recording could not give, the time span and the rate."""

    recording: str = ""
    out: str = ""
    profile: str = ""
    compression: str = ""
    rig: str = ""
    geometry: str = ""
    valid: int = 0  # = valid_samples
    invalid: int = 0
    decode_errors: int = 0  # frames that were not a pose sample: counted, not exported
    truncated_bytes: int = 0
    dropped_by_recorder: int = 0
    lost_upstream: int = 0
    messages: dict[str, int] = field(default_factory=dict)
    start_t_ns: int | None = None
    end_t_ns: int | None = None
    out_bytes: int = 0  # = bytes
    elapsed_s: float = 0.0
    samples_per_s: float | None = None


def write(recording_path: Path, out_path: Path, options: ExportOptions | None = None) -> McapReport:
    """Convert ``recording_path`` into ``out_path`` (``stringpose export RECORDING --to mcap -o OUT`` with plain
    options, ``stringpose export-mcap`` with :class:`McapOptions`); returns the report.

    The output is written to ``<out>.partial`` and renamed when complete, so a failed export leaves no MCAP file
    that looks whole; an existing ``out_path`` is an error unless ``options.overwrite``.
    """
    opts = options if isinstance(options, McapOptions) else McapOptions(overwrite=bool(options and options.overwrite))
    recording_path, out_path = Path(recording_path), Path(out_path)
    if out_path.exists() and not opts.overwrite:
        raise FileExistsError(f"{out_path} exists; choose another name or pass overwrite")
    rec = Recording(recording_path)  # raises RecordingError for a file that is not a recording
    rig = str(rec.header.get("rig", "rig1"))
    geom = _geometry(opts.geometry)
    partial = out_path.with_name(out_path.name + ".partial")
    t0 = time.perf_counter()
    try:
        with open(partial, "wb") as f:
            span, counts = _write_file(f, rec, rig, geom, opts)
    except BaseException:
        partial.unlink(missing_ok=True)  # never a half-written MCAP left behind
        raise
    partial.replace(out_path)
    elapsed = time.perf_counter() - t0
    size = out_path.stat().st_size
    return McapReport(
        format="mcap", outputs=[str(out_path)], clock="wall", read={"problems": _problems(rec)},
        samples=span.samples, valid_samples=span.valid, bytes=size, recording=str(recording_path),
        out=str(out_path), profile=opts.profile, compression=opts.compression, rig=rig,
        geometry=getattr(geom, "name", "?"), out_bytes=size, elapsed_s=elapsed,
        samples_per_s=span.samples / elapsed if elapsed > 0 else None, **_counts(rec, span, counts),
    )  # fmt: skip


def _write_file(f: Any, rec: Recording, rig: str, geom: Any, opts: McapOptions) -> tuple[_Span, dict[str, int]]:
    """The MCAP into the open file ``f``: header, channels, every sample's messages, summary -> (span, counts)."""
    want_ros = opts.profile in ("foxglove+ros2", "ros2")
    want_fox = opts.profile in ("foxglove+ros2", "foxglove")
    ros = Ros2Messages(rig, distro=opts.distro) if want_ros else None
    span = _Span()
    w = Writer(f, chunk_size=opts.chunk_size, compression=COMPRESSIONS[opts.compression])
    w.start(profile="ros2" if opts.profile == "ros2" else "", library="stringpose export (mcap-python)")
    out = _Channels(w, f"/stringpose/{rig}")
    _register(out, opts.distro if ros is not None else None, want_fox)
    scene = _Scene(geom.base_mm, geom.helmet_mm, opts.scene_hz)
    for r in rec.samples():
        span.add(r.sample)
        _put_sample(out, r.sample, ros, scene if want_fox else None)
    w.finish()
    return span, out.counts


def _counts(rec: Recording, span: _Span, messages: dict[str, int]) -> dict[str, Any]:
    """The report's counts: samples (valid, invalid), what the recording could not give, messages per topic."""
    return {
        "valid": span.valid,
        "invalid": span.samples - span.valid,
        "decode_errors": rec.decode_errors,
        "truncated_bytes": rec.truncated_bytes,
        "dropped_by_recorder": rec.dropped,
        "lost_upstream": sum(int(x.get("count", 0)) for x in rec.lost),
        "messages": messages,
        "start_t_ns": span.first_t,
        "end_t_ns": span.last_t,
    }


def _problems(rec: Recording) -> list[str]:
    """What of the recording was not intact, as sentences (the report's ``read.problems``)."""
    problems = []
    if rec.decode_errors:
        problems.append(f"{rec.decode_errors} frames were not pose samples (not exported)")
    if rec.truncated_bytes:
        problems.append(f"{rec.truncated_bytes} bytes at the end were a torn frame (not exported)")
    return problems


class _Channels:
    """The MCAP's channels under ``prefix``: registered once, then one message at a time with its own sequence."""

    def __init__(self, writer: Writer, prefix: str) -> None:
        self.w, self.prefix = writer, prefix
        self.ids: dict[str, int] = {}
        self.seqs: dict[str, int] = {}
        self.counts: dict[str, int] = {}

    def channel(self, topic: str, schema_name: str, schema_enc: str, schema_data: bytes, msg_enc: str) -> None:
        sid = self.w.register_schema(name=schema_name, encoding=schema_enc, data=schema_data)
        self.ids[topic] = self.w.register_channel(
            topic=f"{self.prefix}/{topic}", message_encoding=msg_enc, schema_id=sid
        )
        self.seqs[topic] = 0
        self.counts[f"{self.prefix}/{topic}"] = 0

    def put(self, topic: str, t_ns: int, data: bytes) -> None:
        self.seqs[topic] += 1
        self.w.add_message(self.ids[topic], log_time=t_ns, data=data, publish_time=t_ns, sequence=self.seqs[topic])
        self.counts[f"{self.prefix}/{topic}"] += 1


def _register(out: _Channels, ros_distro: str | None, want_fox: bool) -> None:
    """The ROS 2 channels (``pose``, ``pose_status``) when ``ros_distro``, the Foxglove ones when ``want_fox``."""
    if ros_distro is not None:
        ts = typestore(ros_distro)
        for topic, ros_type in (("pose", POSE_TYPE), ("pose_status", STATUS_TYPE)):
            out.channel(topic, ros_type, "ros2msg", ts.generate_msgdef(ros_type, ros_version=2)[0].encode(), "cdr")
    if want_fox:
        for topic, cls in (("foxglove/pose", fx.PoseInFrame), ("tf", fx.FrameTransforms), ("scene", fx.SceneUpdate)):
            sc = cls.get_schema()
            out.channel(topic, sc.name, sc.encoding, bytes(sc.data), "protobuf")
        out.channel("sample", fx.SAMPLE_SCHEMA["title"], "jsonschema", json.dumps(fx.SAMPLE_SCHEMA).encode(), "json")


class _Scene:
    """The 3D scene's schedule: the rig once at the first sample, then the strings every ``1 / scene_hz`` s."""

    def __init__(self, base_mm: Any, helmet_mm: Any, scene_hz: float) -> None:
        self.base_mm, self.helmet_mm = base_mm, helmet_mm
        self.every_ns = int(1e9 / scene_hz) if scene_hz > 0 else None
        self.next_ns: int | None = None

    def put(self, out: _Channels, s: Any, t: int) -> None:
        if self.next_ns is None:
            out.put("scene", t, fx.rig_scene(self.base_mm, self.helmet_mm, t).encode())
            self.next_ns = t
        if self.every_ns is not None and t >= self.next_ns:
            out.put("scene", t, fx.strings_scene(self.base_mm, self.helmet_mm, s).encode())
            self.next_ns = t + self.every_ns


def _put_sample(out: _Channels, s: Any, ros: Ros2Messages | None, scene: _Scene | None) -> None:
    """One sample's messages: the ROS 2 pose (valid only) and status; the Foxglove pose and transform (valid only),
    the scene when due and the sample's quality (``scene`` None: no Foxglove channels)."""
    t = s.t_ns
    if ros is not None:
        if s.valid:
            out.put("pose", t, ros.pose_cdr(s))
        out.put("pose_status", t, ros.status_cdr(s))
    if scene is not None:
        if s.valid:
            out.put("foxglove/pose", t, fx.pose_in_frame(s).encode())
            out.put("tf", t, fx.frame_transforms(s).encode())
        scene.put(out, s, t)
        out.put("sample", t, json.dumps(fx.sample_json(s), separators=(",", ":")).encode())


class _Span:
    """Samples and valid ones counted, and the first and last wall-clock stamps seen."""

    def __init__(self) -> None:
        self.samples = self.valid = 0
        self.first_t: int | None = None
        self.last_t: int | None = None

    def add(self, s: Any) -> None:
        t = s.t_ns
        self.samples += 1
        self.first_t = t if self.first_t is None else min(self.first_t, t)
        self.last_t = t if self.last_t is None else max(self.last_t, t)
        if s.valid:
            self.valid += 1
