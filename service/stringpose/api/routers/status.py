"""``/api/v1/status``: core alive (liveliness), board link, loop rate and lateness, homed, calibration, sample age."""

from __future__ import annotations

import time
from dataclasses import asdict

from fastapi import APIRouter, Request

from stringpose_client.messages import flag_names

from ..console.frames import LOOP_FIELDS
from ..models import StatusReport
from .deps import Svc

router = APIRouter(prefix="/api/v1", tags=["status"])




def _last_sample(pose, age_s: float | None) -> dict:
    return {
        "age_s": age_s,
        "seq": pose.seq,
        "valid": pose.valid,
        "flags": pose.flags,
        "flag_names": flag_names(pose.flags),
        "calibration": pose.calibration,
        "wall_clock_age_s": (time.time_ns() - pose.t_ns) / 1e9,
    }


@router.get("/status", summary="health of the rig as this API sees it", response_model=StatusReport)
async def get_status(svc: Svc, request: Request) -> dict:
    snap = svc.link.snapshot()
    st = snap["status"]
    pose = snap["pose"]
    running = svc.jobs.running(svc.rig_id)
    saved_homing = svc.homing_file.load()
    try:
        active = svc.store.active_id()
    except Exception as exc:  # a damaged pointer shows here rather than breaking /status
        active = f"<unreadable: {exc}>"
    out = {
        "rig_id": svc.rig_id,
        "t_ns": time.time_ns(),
        "core": {
            "alive": snap["core_alive"],
            "epoch": snap["core_epoch"],
            "liveliness_key": svc.link.keys.alive,
            "status_age_s": snap["status_age_s"],
            "endpoints": svc.link.connect,
            "zenoh_connected": snap.get("zenoh_connected", True),
            "zenoh_error": snap.get("zenoh_error"),
        },
        "board_link": st.board_link if st else None,
        "board_info": st.board_info if st else None,
        "loop": None if st is None else {k: getattr(st, k) for k in LOOP_FIELDS},
        "homed": st.homed if st else None,
        "homing_mode": st.homing_mode if st else None,
        "saved_homing": None if saved_homing is None else saved_homing.to_dict(),
        "calibration": {"core": st.calibration if st else None, "store_active": active},
        "last_sample": None if pose is None else _last_sample(pose, snap["pose_age_s"]),
        "samples_received": snap["pose_count"],
        "job": None if running is None else {"id": running.id, "kind": running.kind, "state": running.state},
        "positioner": {
            "kind": getattr(svc.positioner, "name", "?"),
            "error": request.app.state.positioner_error,
        },
        "resync": svc.resync_log[-1] if svc.resync_log else None,
        # the core's tick thread: SCHED_FIFO granted or not, and why not (docs/realtime.md); None before a status
        "realtime": None if st is None else {
            "granted": st.realtime, "priority": st.realtime_priority, "reason": st.realtime_reason,
        },
    }
    if st is not None:
        out["core_status"] = {k: v for k, v in asdict(st).items() if k not in ("board_info",)}
    return out
