"""The robot runner's telemetry: ``RunnerConfig(telemetry=Telemetry(rrd=..., jsonl=...))``.

Per tick: what reached the robot (the command after the safety layer, or a hold/stop), the queue depth and
the safety layer's new events (clips, rate limits, repeats, holds, stops, refused frames); per chunk: the
round trip, the ticks it came late and how it joined the queue (ticks overlapping the plan it replaced and
the largest change it made to the next action). Written to a rerun recording and/or a JSONL log, one object
a line, ``"event"`` saying which: ``start``, ``tick``, ``chunk``, ``end``.

The control loop must not wait for it: a tick appends a few numbers to lists, and every ``flush_every``
ticks they go to rerun as columns and to the log as one write. Its own time is counted (``busy_s``: the
control thread's CPU time inside these hooks, so a policy computing in another thread of the process is not
counted as telemetry), and its cost per tick can be read off any run (:attr:`Telemetry.ms_per_tick`).
"""

from __future__ import annotations

import json
import logging
import math
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger("mamba_policy.telemetry")
WARN_EVENTS = {"clipped", "rate_limited", "repeated", "stale_frame", "future_frame", "repeated_frame",
               "bad_timestamp", "bad_observation", "invalid_shape", "invalid_nan", "no_current_action"}
ERROR_EVENTS = {"stop", "clock_fault", "hold"}
OUTCOMES = {"sent": 0, "repeated": 1, "held": 2, "stopped": 3}
JOIN_SERIES = ("late_ticks", "overlap_ticks", "join_jump")


class Telemetry:
    """Hooks the :class:`~mamba_policy.deploy.runner.Runner` calls (``on_start``, ``on_tick``, ``on_chunk``,
    ``on_end``). ``rrd``: a ``.rrd`` file (needs the viz extra), ``jsonl``: a log file; ``serve`` streams to
    rerun's web viewer on 127.0.0.1 (``web_url``) as the robot runs."""

    def __init__(self, rrd: str | os.PathLike | None = None, jsonl: str | os.PathLike | None = None, *,
                 serve: bool = False, flush_every: int = 50) -> None:
        if rrd is None and jsonl is None and not serve:
            raise ValueError("telemetry needs somewhere to write: rrd=F.rrd, jsonl=F.jsonl or serve=True")
        if not (isinstance(flush_every, int) and flush_every >= 1):
            raise ValueError(f"flush_every must be a positive number of ticks, got {flush_every!r}")
        self.flush_every = flush_every
        self.viewer = None
        if rrd is not None or serve:
            from .stream import open_viewer

            self.viewer = open_viewer("mamba-policy runner", save=rrd, serve=serve, blueprint=telemetry_blueprint())
        self.web_url = self.viewer.web_url if self.viewer else None
        self._log = None
        if jsonl is not None:
            path = Path(jsonl)
            path.parent.mkdir(parents=True, exist_ok=True)
            self._log = open(path, "w", encoding="utf-8")  # noqa: SIM115 - closed by on_end/close
        self.busy_s, self.ticks, self.runs = 0.0, 0, 0
        self._t0: float | None = None
        self._offset, self._next_tick = 0, 0  # each run (start()) continues the timeline of the one before
        self._last_event: Any = None
        self._lines: list[str] = []
        self._reset_columns()

    def _reset_columns(self) -> None:
        self._tick: list[int] = []
        self._time: list[float] = []
        self._queue: list[int] = []
        self._outcome: list[int] = []
        self._command_tick: list[int] = []
        self._command_time: list[float] = []
        self._command: list[np.ndarray] = []
        self._chunks: list[dict] = []
        self._events: list[tuple[int, float, str, str]] = []

    # ------------------------------------------------------------------ hooks

    def on_start(self, runner: Any, info: dict) -> None:
        """The run's settings and the start's round-trip probe (``Runner.start``'s info)."""
        t = time.thread_time()
        if self._t0 is None:
            self._t0 = _clock(runner, 0.0)
        self._offset = self._next_tick
        self.runs += 1
        self._last_event = runner.safety.events[-1] if runner.safety.events else None
        c = runner.config
        settings = {"period_s": runner.period, "chunk_length": runner.chunk_length,
                    "n_action_steps": runner.n_action_steps, "n_obs_steps": runner.n_obs_steps,
                    "action_dim": runner.action_dim, "join": c.join, "inpaint": c.inpaint,
                    "low": runner.safety.low.tolist(), "high": runner.safety.high.tolist(),
                    "max_delta": runner.safety.max_delta.tolist(), "camera_config_hash": runner.camera_hash}
        self._lines.append(_json({"event": "start", "run": self.runs - 1, "tick": self._offset,
                                  **_plain(info), **settings}))
        if self.viewer is not None:
            import rerun as rr

            rec = self.viewer.rec
            names = [f"a[{i}]" for i in range(runner.action_dim)]
            rec.log("robot/command", rr.SeriesLines(names=names), static=True)
            rec.log("runner/chunks/joins", rr.SeriesLines(names=list(JOIN_SERIES)), static=True)
            rec.log("runner/outcome", rr.SeriesLines(names=["0 sent, 1 repeated, 2 held, 3 stopped"]), static=True)
            rec.log("runner/info", rr.TextDocument("\n".join(f"- {k}: {v}" for k, v in {**_plain(info),
                                                                                          **settings}.items())),
                    static=True)
        self.busy_s += time.thread_time() - t

    def on_tick(self, runner: Any, tick: int, outcome: str) -> None:
        """One tick: the queue after it, what reached the robot, the safety layer's new events."""
        t = time.thread_time()
        now = self._now(runner)
        queued = sum(1 for k in runner.queue if k > tick)
        tick += self._offset
        self._next_tick = tick + 1
        self._tick.append(tick)
        self._time.append(now)
        self._queue.append(queued)
        self._outcome.append(OUTCOMES.get(outcome, -1))
        line: dict[str, Any] = {"event": "tick", "tick": tick, "t": round(now, 6), "outcome": outcome,
                                "queue": queued}
        if outcome in ("sent", "repeated"):
            command = runner.safety.last_sent  # a copy
            if command is not None:
                self._command_tick.append(tick)
                self._command_time.append(now)
                self._command.append(command)
                line["command"] = command.tolist()
        events = self._new_events(runner.safety.events)
        if events:
            line["events"] = [[kind, detail] for _, kind, detail in events]
            self._events.extend((tick, now, kind, detail) for _, kind, detail in events)
        self._lines.append(_json(line))
        self.ticks += 1
        if len(self._tick) >= self.flush_every:
            self.flush()
        self.busy_s += time.thread_time() - t

    def on_chunk(self, runner: Any, start: int, tick: int, actions: np.ndarray, rtt: float,
                 before: dict[int, np.ndarray]) -> None:
        """A valid chunk for observation tick ``start`` arrived at ``tick`` after ``rtt`` s and was joined
        into the queue; ``before`` is the queue it replaced."""
        t = time.thread_time()
        after = runner.queue
        overlap = [k for k in after if k in before]
        jump = max((float(np.max(np.abs(np.asarray(after[k], np.float64) - before[k]))) for k in overlap[:1]),
                   default=0.0) if overlap else 0.0
        now = self._now(runner)
        chunk = {"tick": tick + self._offset, "t": now, "start_step": start, "rtt_ms": rtt * 1e3, "late_ticks": max(0, tick - start),
                 "overlap_ticks": len(overlap), "join_jump": jump}
        self._chunks.append(chunk)
        self._lines.append(_json({"event": "chunk", **chunk}))
        self.busy_s += time.thread_time() - t

    def on_end(self, runner: Any) -> None:
        """The run ended (the hold and stop are in the safety log): its last events and summary, then flush."""
        t = time.thread_time()
        now = self._now(runner)
        tick = self._next_tick
        events = self._new_events(runner.safety.events)
        self._events.extend((tick, now, kind, detail) for _, kind, detail in events)
        summary = {"runner": dict(runner.stats), "safety": runner.safety.summary(), "telemetry_ticks": self.ticks,
                   "telemetry_ms_per_tick": self.ms_per_tick}
        self._lines.append(_json({"event": "end", "tick": tick, "t": round(now, 6),
                                  "events": [[k, d] for _, k, d in events], **summary}))
        self.flush()
        self.busy_s += time.thread_time() - t

    # ------------------------------------------------------------------ output

    def _now(self, runner: Any) -> float:
        """Seconds on the loop's clock since the first start (read unchecked: the safety layer judges the
        clock, telemetry only stamps with it)."""
        return _clock(runner, self._t0 or 0.0) - (self._t0 or 0.0)

    @property
    def ms_per_tick(self) -> float:
        """Milliseconds this telemetry spent per tick so far (its hooks and flushes)."""
        return self.busy_s / self.ticks * 1e3 if self.ticks else 0.0

    def _new_events(self, events: Any) -> list[tuple[float, str, str]]:
        """The safety log's entries since the last look (it is a bounded deque: found by identity)."""
        if not events or events[-1] is self._last_event:
            return []
        new = []
        for entry in reversed(events):
            if entry is self._last_event:
                break
            new.append(entry)
        self._last_event = events[-1]
        return new[::-1]

    def flush(self) -> None:
        """What the last ticks buffered, to the log (one write) and to rerun (a column per series)."""
        if self._log is not None and self._lines:
            try:
                self._log.write("\n".join(self._lines) + "\n")
                self._log.flush()
            except OSError as err:  # a full disk must not stop the robot: the log stops, the run goes on
                log.warning("telemetry log stopped: %s", err)
                self._log = None
        self._lines = []
        if self.viewer is not None and self._tick:
            self._send()
        self._reset_columns()

    def _send(self) -> None:
        import rerun as rr

        rec = self.viewer.rec

        def index(ticks: list[int], times: list[float]) -> list[Any]:
            return [rr.TimeColumn("tick", sequence=np.asarray(ticks, np.int64)),
                    rr.TimeColumn("time", duration=np.asarray(times, np.float64))]

        idx = index(self._tick, self._time)
        rec.send_columns("runner/queue_depth", indexes=idx, columns=rr.Scalars.columns(scalars=self._queue))
        rec.send_columns("runner/outcome", indexes=idx, columns=rr.Scalars.columns(scalars=self._outcome))
        if self._command:
            rec.send_columns("robot/command", indexes=index(self._command_tick, self._command_time),
                             columns=rr.Scalars.columns(scalars=np.stack(self._command)))
        if self._chunks:  # one column each for the round trip and the joins: every send costs ~1 ms
            cidx = index([c["tick"] for c in self._chunks], [c["t"] for c in self._chunks])
            rec.send_columns("runner/chunks/rtt_ms", indexes=cidx,
                             columns=rr.Scalars.columns(scalars=[c["rtt_ms"] for c in self._chunks]))
            joins = np.array([[c[k] for k in JOIN_SERIES] for c in self._chunks], np.float64)
            rec.send_columns("runner/chunks/joins", indexes=cidx, columns=rr.Scalars.columns(scalars=joins))
        if self._events:
            eidx = index([e[0] for e in self._events], [e[1] for e in self._events])
            levels = ["ERROR" if e[2] in ERROR_EVENTS else "WARN" if e[2] in WARN_EVENTS else "INFO"
                      for e in self._events]
            rec.send_columns("safety/events", indexes=eidx, columns=rr.TextLog.columns(
                text=[f"{e[2]}: {e[3]}" if e[3] else e[2] for e in self._events], level=levels))

    def close(self) -> None:
        """Flush and finish the files (the runner's ``on_end`` flushes; call this when the session is over)."""
        self.flush()
        if self._log is not None:
            self._log.close()
            self._log = None
        if self.viewer is not None:
            self.viewer.close()

    def __enter__(self) -> "Telemetry":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _clock(runner: Any, default: float) -> float:
    try:
        t = float(runner.clock())
    except (TypeError, ValueError):
        return default
    return t if math.isfinite(t) else default


def _plain(d: dict) -> dict:
    """JSON-safe values (numpy scalars, non-finite floats as None)."""
    out = {}
    for k, v in d.items():
        if isinstance(v, np.generic):
            v = v.item()
        if isinstance(v, float) and not math.isfinite(v):
            v = None
        out[k] = v
    return out


def _json(d: dict) -> str:
    return json.dumps(d, separators=(",", ":"), allow_nan=False, default=str)


def read_log(path: str | os.PathLike) -> list[dict]:
    """The telemetry log's records, in order (a script's way in: ``[r for r in read_log(p) if r["event"] == "chunk"]``)."""
    with open(path, encoding="utf-8") as f:
        return [json.loads(line) for line in f if line.strip()]


def telemetry_blueprint() -> Any:
    """The robot's commands over the queue depth and round trips, beside the safety log."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(rrb.TimeSeriesView(origin="robot/command", name="commands that reached the robot"),
                         rrb.TimeSeriesView(origin="runner/queue_depth", name="queue depth (ticks)"),
                         rrb.TimeSeriesView(origin="runner/chunks", name="chunks: round trip, joins")),
            rrb.Vertical(rrb.TextLogView(origin="safety/events", name="safety events"),
                         rrb.TextDocumentView(origin="runner/info", name="run")),
            column_shares=[3, 2]),
        rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"))
