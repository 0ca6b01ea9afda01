"""The Prometheus metrics of the control plane, built at scrape time from the link, the jobs and the request counts
(served at ``/metrics`` by ``routers/metrics.py``)."""

from __future__ import annotations

from typing import Any

from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

from .service import RigService


class MetricsCollector:
    """Builds every metric at scrape time (nothing is kept between scrapes but the counts the app keeps).

    svc: the rig service (link, jobs, commands); state: the app's state (its HTTP request counts and the open
    console streams)."""

    def __init__(self, svc: RigService, state: Any) -> None:
        self.svc = svc
        self.state = state
        self.rig = svc.rig_id

    def gauge(self, name, doc, value):
        g = GaugeMetricFamily(name, doc, labels=["rig"])
        if value is not None:
            g.add_metric([self.rig], float(value))
        return g

    def counter(self, name, doc, value):
        c = CounterMetricFamily(name, doc, labels=["rig"])
        if value is not None:
            c.add_metric([self.rig], float(value))
        return c

    def collect(self):
        snap = self.svc.link_snapshot()
        yield from self._link(snap)
        if snap["status"] is not None:
            yield from self._status(snap["status"])
        yield from self._api()

    def _link(self, snap):
        gauge, counter = self.gauge, self.counter
        yield gauge("stringpose_core_alive", "1 when the core's liveliness token is present", int(snap["core_alive"]))
        yield counter("stringpose_core_epochs", "times the core's liveliness token appeared", snap["core_epoch"])
        yield gauge("stringpose_status_age_seconds", "age of the last status message", snap["status_age_s"])
        yield gauge("stringpose_pose_age_seconds", "age of the last pose sample received", snap["pose_age_s"])
        yield counter("stringpose_pose_samples_received", "pose samples received by the API", snap["pose_count"])

    def _status(self, st):
        gauge, counter = self.gauge, self.counter
        yield gauge("stringpose_loop_rate_hz", "measured loop rate", st.rate_hz)
        yield gauge("stringpose_loop_target_rate_hz", "target loop rate", st.target_rate_hz)
        yield gauge("stringpose_lateness_p50_us", "tick lateness, median", st.lateness_p50_us)
        yield gauge("stringpose_lateness_p99_us", "tick lateness, 99th percentile", st.lateness_p99_us)
        yield gauge("stringpose_lateness_max_us", "tick lateness, maximum", st.lateness_max_us)
        yield counter("stringpose_missed_ticks", "ticks missed by the core", st.missed_ticks)
        yield counter("stringpose_late_ticks", "late ticks", st.late_ticks)
        yield counter("stringpose_board_timeouts", "board read timeouts", st.board_timeouts)
        yield counter("stringpose_board_errors", "board errors", st.board_errors)
        yield counter("stringpose_fk_failures", "FK failures", st.fk_failures)
        yield gauge("stringpose_valid_fraction", "fraction of valid samples", st.valid_fraction)
        counters = st.counters or {}
        for key, name, doc in (
            ("ambiguous", "ambiguous_samples", "samples invalid: another solution of the lengths in the workspace"),
            ("near_singular", "near_singular_samples", "samples invalid next to a singular configuration"),
            ("searches", "uniqueness_searches", "ticks that searched the workspace (no valid pose to track from)"),
            ("after_gap", "after_gap_samples", "samples held invalid after a blind gap (no reading for a while)"),
            ("gap_holds", "gap_holds", "blind gaps the core held the samples after"),
        ):
            if key in counters:
                yield counter(f"stringpose_{name}", doc, counters[key])
        yield gauge(
            "stringpose_core_realtime",
            "1 when the core's tick thread runs SCHED_FIFO (docs/realtime.md)",
            int(st.realtime),
        )
        yield gauge(
            "stringpose_core_realtime_priority",
            "the tick thread's SCHED_FIFO priority (0: normal)",
            st.realtime_priority,
        )
        yield gauge("stringpose_homed", "1 when homed", int(st.homed))
        yield gauge("stringpose_homing_mode", "1 in homing mode", int(st.homing_mode))
        yield gauge("stringpose_board_link_ok", "1 when the board link is ok", int(st.board_link == "ok"))

    def _api(self):
        state, svc, rig = self.state, self.svc, self.rig
        jobs = CounterMetricFamily(
            "stringpose_api_jobs", "finished jobs by kind and final state", labels=["kind", "state"]
        )
        for key, n in sorted(svc.job_counts().items()):
            kind, _, js = key.rpartition("_")
            jobs.add_metric([kind, js], n)
        yield jobs
        running = GaugeMetricFamily("stringpose_api_job_running", "1 while a job runs", labels=["rig"])
        running.add_metric([rig], 1.0 if svc.running_job() else 0.0)
        yield running
        reqs = CounterMetricFamily(
            "stringpose_api_http_requests",
            "HTTP requests by method, route and status",
            labels=["method", "route", "code"],
        )
        for (method, route, code), n in sorted(state.http_requests.items()):
            reqs.add_metric([method, route, str(code)], n)
        yield reqs
        cmds = CounterMetricFamily("stringpose_api_zenoh_commands", "Zenoh commands sent / failed", labels=["result"])
        sent, failed, retried = svc.command_counts()
        cmds.add_metric(["sent"], sent)
        cmds.add_metric(["failed"], failed)
        cmds.add_metric(["retried"], retried)  # timed out, idempotent: sent again
        yield cmds
        yield self.gauge(
            "stringpose_console_streams", "open operator-console live streams", getattr(state, "console_streams", 0)
        )
