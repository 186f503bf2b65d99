"""Evaluation rollouts in rerun (`mamba-policy eval --rerun F.rrd`): each episode under
``episodes/<index>/`` with the clouds the policy saw, the actions executed, every predicted chunk drawn as
a trajectory and the outcome marked.

MetaWorld's actions move the end effector's target: ``xyz += action[:3] * action_scale`` (1/100 in
metaworld's SawyerXYZEnv), so a chunk is drawn as the 3-D points it would lead the tool centre through,
from where the tool centre was when the chunk was predicted. Other suites' chunks are drawn as series.
The timeline is ``tick`` (the step in the episode) and, where the simulator's step is known, ``time``.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from . import require_rerun
from .dataset import SIM_STEP_SECONDS
from .stream import colour_by_height, log_series_names, open_viewer, real_points, series_names

METAWORLD_ACTION_SCALE = 1.0 / 100
PLAN, PATH, SUCCESS, FAILURE = (60, 120, 255), (250, 170, 30), (40, 180, 60), (220, 40, 40)


def chunk_points(task: str, tcp: np.ndarray, chunk: np.ndarray) -> np.ndarray | None:
    """Where a chunk of MetaWorld actions leads the tool centre (len(chunk) + 1, 3), starting at ``tcp``;
    None for a suite whose actions are not end-effector displacements."""
    if not task.startswith("metaworld/") or chunk.shape[-1] < 3:
        return None
    steps = np.clip(np.asarray(chunk, np.float64)[:, :3], -1.0, 1.0) * METAWORLD_ACTION_SCALE
    return np.vstack([tcp[:3], tcp[:3] + np.cumsum(steps, axis=0)])


@dataclass
class _Episode:
    steps: int = 0  # steps executed so far
    logged: int = -1  # the last tick whose observation was drawn
    path: list = field(default_factory=list)  # tool-centre positions seen


class RolloutRecorder:
    """Called by :func:`mamba_policy.evaluate.rollout` after each chunk and at each episode's end; writes
    one ``.rrd`` (:meth:`close` finishes it). Needs only what the rollout has in the parent process."""

    def __init__(self, path: str | os.PathLike, task: str, n_obs_steps: int, crop_box: Any = None,
                 serve: bool = False) -> None:
        require_rerun()
        self.task, self.n_obs_steps = task, n_obs_steps
        self.viewer = open_viewer(f"mamba-policy eval {task}", save=path, serve=serve)
        self.rec = self.viewer.rec
        self.step_s = SIM_STEP_SECONDS.get(task.split("/", 1)[0])
        self.crop = crop_box if crop_box is not None else _crop_of(task)
        self.episodes: dict[int, _Episode] = {}
        self.outcomes: dict[int, bool] = {}
        self.rec.log("episodes", require_rerun().ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    def _index(self, ticks: Sequence[int]) -> list[Any]:
        rr = require_rerun()
        ticks = np.asarray(ticks, np.int64)
        cols = [rr.TimeColumn("tick", sequence=ticks)]
        if self.step_s is not None:
            cols.append(rr.TimeColumn("time", duration=ticks * self.step_s))
        return cols

    def _time(self, tick: int) -> None:
        self.rec.set_time("tick", sequence=tick)
        if self.step_s is not None:
            self.rec.set_time("time", duration=tick * self.step_s)

    def _start(self, e: int, obs_pos: np.ndarray) -> _Episode:
        rr = require_rerun()
        root = f"episodes/{e:03d}"
        if self.crop is not None:
            lo, hi = np.asarray(self.crop, np.float64)
            self.rec.log(f"{root}/crop_box", rr.Boxes3D(mins=[lo], sizes=[hi - lo], colors=[(220, 40, 40)]),
                         static=True)
        log_series_names(self.rec, f"{root}/plots/action", series_names("action", self._action_dim, self._attrs))
        log_series_names(self.rec, f"{root}/plots/agent_pos", series_names("agent_pos", obs_pos.shape[-1], self._attrs))
        self.episodes[e] = _Episode()
        return self.episodes[e]

    @property
    def _attrs(self) -> dict:
        return {"suite": self.task.split("/", 1)[0]}

    def chunk(self, episodes: Sequence[int], obs: dict[str, np.ndarray], chunks: np.ndarray,
              steps: Sequence[int]) -> None:
        """Episodes ``episodes`` were given observations ``obs`` (n, To, ...), predicted ``chunks`` (n, Ta,
        Da) and have executed ``steps`` steps in all now (fewer than Ta more when one ended mid-chunk)."""
        self._action_dim = int(np.shape(chunks)[-1])
        for i, e in enumerate(episodes):
            state = self.episodes.get(e) or self._start(e, obs["agent_pos"][i])
            self._observations(e, state, obs["point_cloud"][i], obs["agent_pos"][i])
            self._plan(e, state, obs["agent_pos"][i][-1], np.asarray(chunks[i]))
            done = int(steps[i]) - state.steps
            self._executed(e, state.steps, np.asarray(chunks[i])[:max(0, done)])
            state.steps = int(steps[i])

    def _observations(self, e: int, state: _Episode, clouds: np.ndarray, poses: np.ndarray) -> None:
        """The To frames the policy saw, each at its own tick (the first ones repeat the reset's); sent as
        columns, one call for all of them (each call into rerun costs a fraction of a millisecond)."""
        rr = require_rerun()
        root = f"episodes/{e:03d}"
        first = state.steps - (len(clouds) - 1)
        new = [j for j in range(len(clouds)) if first + j > state.logged and first + j >= 0]
        if not new:
            return
        ticks = [first + j for j in new]
        pts = [real_points(clouds[j]) for j in new]
        flat = np.concatenate(pts)
        z = (float(self.crop[0][2]), float(self.crop[1][2])) if self.crop is not None else (0.0, 0.5)
        colours = flat[:, 3:6].astype(np.uint8) if flat.shape[1] >= 6 else colour_by_height(flat[:, 2], *z)
        idx = self._index(ticks)
        self.rec.send_columns(f"{root}/cloud", indexes=idx, columns=rr.Points3D.columns(
            positions=flat[:, :3], colors=colours).partition([len(p) for p in pts]))
        pos = np.asarray(poses, np.float64)[new]
        self.rec.send_columns(f"{root}/plots/agent_pos", indexes=idx, columns=rr.Scalars.columns(scalars=pos))
        if self.task.startswith("metaworld/"):
            state.path.extend(pos[:, :3])
        state.logged = ticks[-1]

    def _plan(self, e: int, state: _Episode, pos: np.ndarray, chunk: np.ndarray) -> None:
        """The chunk predicted at this tick: its trajectory in 3-D (MetaWorld), and the path so far."""
        rr = require_rerun()
        root = f"episodes/{e:03d}"
        self._time(state.steps)
        pts = chunk_points(self.task, np.asarray(pos, np.float64), chunk)
        if pts is not None:
            self.rec.log(f"{root}/chunk", rr.LineStrips3D([pts], colors=[PLAN], radii=0.003))
            if len(state.path) > 1:
                self.rec.log(f"{root}/path", rr.LineStrips3D([np.stack(state.path)], colors=[PATH], radii=0.002))
        else:  # the plan as series ahead of the executed actions
            self.rec.send_columns(f"{root}/plots/chunk", indexes=self._index(state.steps + np.arange(len(chunk))),
                                  columns=rr.Scalars.columns(scalars=np.asarray(chunk, np.float64)))

    def _executed(self, e: int, start: int, actions: np.ndarray) -> None:
        if not len(actions):
            return
        rr = require_rerun()
        self.rec.send_columns(f"episodes/{e:03d}/plots/action", indexes=self._index(start + np.arange(len(actions))),
                              columns=rr.Scalars.columns(scalars=np.asarray(actions, np.float64)))

    def episode_end(self, record: dict) -> None:
        """An episode's result (evaluate's per-episode record): marked at its last tick."""
        rr = require_rerun()
        e, ok = int(record["index"]), bool(record["success"])
        self.outcomes[e] = ok
        root = f"episodes/{e:03d}"
        state = self.episodes.get(e) or _Episode()
        self._time(int(record["steps"]))
        text = f"episode {e} (seed {record.get('seed')}): {'success' if ok else 'failure'} after {record['steps']} steps"
        self.rec.log(f"{root}/outcome", rr.TextLog(text, level="INFO" if ok else "WARN"))
        self.rec.log(f"{root}/plots/success", rr.Scalars([1.0 if ok else 0.0]))
        if state.path:
            self.rec.log(f"{root}/outcome", rr.Points3D([state.path[-1]], colors=[SUCCESS if ok else FAILURE],
                                                        radii=0.03, labels=["success" if ok else "failure"]))

    def close(self) -> None:
        """Send the layout (a tab per episode, named with its outcome) and finish the file."""
        if self.viewer.closed:
            return
        self.rec.send_blueprint(rollout_blueprint(sorted(self.episodes), self.outcomes, self.crop))
        self.viewer.close()


def _crop_of(task: str) -> Any:
    """The task's crop box when its suite has one (MetaWorld), for context in the 3-D view."""
    try:
        from ..sim.suites import get_suite

        return get_suite(task).crop_box(task).to_list()
    except Exception:  # noqa: BLE001 - a suite without a crop box, or not installed: draw none
        return None


def rollout_blueprint(episodes: Sequence[int], outcomes: dict[int, bool] | None = None, crop: Any = None) -> Any:
    """A tab per episode: the 3-D view (its eye on the crop box) beside its action and agent_pos series."""
    import rerun.blueprint as rrb

    from .stream import eye_on

    outcomes = outcomes or {}
    tabs = []
    for e in episodes:
        mark = "" if e not in outcomes else (" ✓" if outcomes[e] else " ✗")
        root = f"episodes/{e:03d}"
        tabs.append(rrb.Horizontal(
            rrb.Spatial3DView(origin=root, name=f"episode {e}{mark}", eye_controls=eye_on(crop)),
            rrb.Vertical(rrb.TimeSeriesView(origin=f"{root}/plots/action", name="executed actions"),
                         rrb.TimeSeriesView(origin=f"{root}/plots/agent_pos", name="agent_pos")),
            column_shares=[3, 2], name=f"episode {e}{mark}"))
    return rrb.Blueprint(rrb.Tabs(*tabs) if tabs else rrb.Spatial3DView(origin="episodes"),
                         rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed"))
