"""A recording (``stringpose record``) -> an MCAP file that opens in Foxglove and in ROS 2 tooling.

    report = write_mcap(Path("run1.sprec"), Path("run1.mcap"))                 # everything
    report = write_mcap(src, out, profile="ros2")                             # only the ROS 2 channels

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
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from mcap.writer import CompressionType, Writer

from stringpose_client.recording import Recording

from ..interop import foxglove_messages as fx
from ..interop.ros2_messages import POSE_TYPE, STATUS_TYPE, Ros2Messages, typestore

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


def write_mcap(
    recording_path: Path,
    out_path: Path,
    *,
    profile: str = "foxglove+ros2",
    compression: str = "zstd",
    chunk_size: int = 1 << 20,
    scene_hz: float = 30.0,
    geometry: Any = None,
    distro: str = "jazzy",
    overwrite: bool = False,
) -> dict[str, Any]:
    """Convert ``recording_path`` into ``out_path``; returns a report (counts per topic, what was skipped and why).

    profile: ``foxglove+ros2`` (all channels), ``ros2`` (only ``pose`` and ``pose_status``, MCAP profile ros2, for
        ``ros2 bag``), ``foxglove`` (only the Foxglove channels)
    geometry: the rig's geometry for the scene (a Geometry or a geometry YAML path; default the designed one)
    The output is written to ``<out>.partial`` and renamed when complete, so a failed export leaves no MCAP file
    that looks whole; an existing ``out_path`` is an error unless ``overwrite``.
    """
    recording_path, out_path = Path(recording_path), Path(out_path)
    if profile not in PROFILES:
        raise ValueError(f"profile {profile!r}: choose one of {', '.join(PROFILES)}")
    if compression not in COMPRESSIONS:
        raise ValueError(f"compression {compression!r}: choose one of {', '.join(COMPRESSIONS)}")
    if not chunk_size >= 1024:
        raise ValueError(f"chunk_size must be at least 1024 bytes, got {chunk_size}")
    if not scene_hz >= 0:
        raise ValueError(f"scene_hz must be >= 0, got {scene_hz}")
    if out_path.exists() and not overwrite:
        raise FileExistsError(f"{out_path} exists; choose another name or pass overwrite")
    rec = Recording(recording_path)  # raises RecordingError for a file that is not a recording
    rig = str(rec.header.get("rig", "rig1"))
    geom = _geometry(geometry)
    base_mm, helmet_mm = geom.base_mm, geom.helmet_mm
    want_ros, want_fox = profile in ("foxglove+ros2", "ros2"), profile in ("foxglove+ros2", "foxglove")
    ros = Ros2Messages(rig, distro=distro) if want_ros else None
    prefix = f"/stringpose/{rig}"
    counts: dict[str, int] = {}
    partial = out_path.with_name(out_path.name + ".partial")
    t0 = time.perf_counter()
    samples = valid = 0
    first_t = last_t = None
    try:
        with open(partial, "wb") as f:
            w = Writer(f, chunk_size=chunk_size, compression=COMPRESSIONS[compression])
            w.start(profile="ros2" if profile == "ros2" else "", library="stringpose export (mcap-python)")
            ch: dict[str, int] = {}

            def channel(topic: str, schema_name: str, schema_enc: str, schema_data: bytes, msg_enc: str) -> None:
                sid = w.register_schema(name=schema_name, encoding=schema_enc, data=schema_data)
                ch[topic] = w.register_channel(topic=f"{prefix}/{topic}", message_encoding=msg_enc, schema_id=sid)
                counts[f"{prefix}/{topic}"] = 0

            if ros is not None:
                ts = typestore(distro)
                for topic, ros_type in (("pose", POSE_TYPE), ("pose_status", STATUS_TYPE)):
                    channel(topic, ros_type, "ros2msg", ts.generate_msgdef(ros_type, ros_version=2)[0].encode(), "cdr")
            if want_fox:
                for topic, cls in (("foxglove/pose", fx.PoseInFrame), ("tf", fx.FrameTransforms),
                                   ("scene", fx.SceneUpdate)):  # fmt: skip
                    sc = cls.get_schema()
                    channel(topic, sc.name, sc.encoding, bytes(sc.data), "protobuf")
                channel(
                    "sample", fx.SAMPLE_SCHEMA["title"], "jsonschema", json.dumps(fx.SAMPLE_SCHEMA).encode(), "json"
                )
            seqs = dict.fromkeys(ch, 0)

            def put(topic: str, t_ns: int, data: bytes) -> None:
                seqs[topic] += 1
                w.add_message(ch[topic], log_time=t_ns, data=data, publish_time=t_ns, sequence=seqs[topic])
                counts[f"{prefix}/{topic}"] += 1

            scene_every_ns = int(1e9 / scene_hz) if scene_hz > 0 else None
            next_scene_ns = None
            for r in rec.samples():
                s = r.sample
                t = s.t_ns
                samples += 1
                first_t = t if first_t is None else min(first_t, t)
                last_t = t if last_t is None else max(last_t, t)
                if s.valid:
                    valid += 1
                if ros is not None:
                    if s.valid:
                        put("pose", t, ros.pose_cdr(s))
                    put("pose_status", t, ros.status_cdr(s))
                if want_fox:
                    if s.valid:
                        put("foxglove/pose", t, fx.pose_in_frame(s).encode())
                        put("tf", t, fx.frame_transforms(s).encode())
                    if next_scene_ns is None:
                        put("scene", t, fx.rig_scene(base_mm, helmet_mm, t).encode())
                        next_scene_ns = t
                    if scene_every_ns is not None and t >= next_scene_ns:
                        put("scene", t, fx.strings_scene(base_mm, helmet_mm, s).encode())
                        next_scene_ns = t + scene_every_ns
                    put("sample", t, json.dumps(fx.sample_json(s), separators=(",", ":")).encode())
            w.finish()
    except BaseException:
        partial.unlink(missing_ok=True)  # never a half-written MCAP left behind
        raise
    partial.replace(out_path)
    elapsed = time.perf_counter() - t0
    return {
        "recording": str(recording_path),
        "out": str(out_path),
        "profile": profile,
        "compression": compression,
        "rig": rig,
        "geometry": getattr(geom, "name", "?"),
        "samples": samples,
        "valid": valid,
        "invalid": samples - valid,
        "decode_errors": rec.decode_errors,  # frames that were not a pose sample: counted, not exported
        "truncated_bytes": rec.truncated_bytes,
        "dropped_by_recorder": rec.dropped,
        "lost_upstream": sum(int(x.get("count", 0)) for x in rec.lost),
        "messages": counts,
        "start_t_ns": first_t,
        "end_t_ns": last_t,
        "out_bytes": out_path.stat().st_size,
        "elapsed_s": elapsed,
        "samples_per_s": samples / elapsed if elapsed > 0 else None,
    }


class _McapReport(dict):
    """``write_mcap``'s report as the export registry's writers give theirs (``as_dict``; ``read.problems``, ``gaps``:
    MCAP keeps every sample, valid or not, so there are no frames and no gaps)."""

    def as_dict(self) -> dict[str, Any]:
        problems = []
        if self.get("decode_errors"):
            problems.append(f"{self['decode_errors']} frames were not pose samples (not exported)")
        if self.get("truncated_bytes"):
            problems.append(f"{self['truncated_bytes']} bytes at the end were a torn frame (not exported)")
        return {"format": "mcap", **self, "read": {"problems": problems}, "gaps": []}


def write(recording_path: Path, out_path: Path, options: Any) -> _McapReport:
    """The export registry's entry (``stringpose export RECORDING --to mcap -o OUT``): ``write_mcap`` with its
    defaults (every channel, zstd chunks); ``options.overwrite`` is honoured, the reconstruction options (scanner
    clock, frames) do not apply to MCAP, which keeps every sample on its own timestamps."""
    return _McapReport(write_mcap(Path(recording_path), Path(out_path), overwrite=bool(options.overwrite)))
