"""Where a moving camera was at each frame: a tf tree (``/tf`` and ``/tf_static``, parent -> child
transforms) or a pose topic, interpolated at the frame's stamp (translation linearly, rotation by slerp).

A wrist camera's extrinsics change every frame; the arm's tf (or its kinematics published as a pose) is
the record of where it was. Sampling it at the depth frame's own capture time, not the nearest tf
message, matters at arm speeds: 0.5 m/s is 5 mm in 10 ms.
"""

from __future__ import annotations

from typing import Any, Iterable, Sequence

import numpy as np

from .errors import MissingTopicError, UnalignedTimestampsError, WrongEncodingError


def quaternion_matrix(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (x, y, z, w), normalised here -> (..., 3, 3) rotations."""
    q = np.asarray(q, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def transforms(translation: np.ndarray, quaternion: np.ndarray) -> np.ndarray:
    """(N, 3) translations and (N, 4) quaternions (x, y, z, w) -> (N, 4, 4)."""
    t = np.asarray(translation, dtype=np.float64).reshape(-1, 3)
    out = np.zeros((len(t), 4, 4))
    out[:, :3, :3] = quaternion_matrix(np.asarray(quaternion, dtype=np.float64).reshape(-1, 4))
    out[:, :3, 3] = t
    out[:, 3, 3] = 1.0
    return out


class PoseTrack:
    """Poses (N, 4, 4) at increasing times, sampled anywhere in their span (or `tolerance` s beyond it)."""

    def __init__(self, times: Sequence[float], translation: np.ndarray, quaternion: np.ndarray, what: str):
        t = np.asarray(times, dtype=np.float64)
        q = np.asarray(quaternion, dtype=np.float64).reshape(-1, 4)
        norm = np.linalg.norm(q, axis=1)
        if len(t) == 0:
            raise MissingTopicError(f"{what}: no poses")
        if not (np.all(np.isfinite(q)) and np.all(norm > 1e-9) and np.all(np.isfinite(translation))):
            k = int(np.flatnonzero(~(np.isfinite(norm) & (norm > 1e-9)))[0]) if not np.all(norm > 1e-9) else 0
            raise WrongEncodingError(f"{what}: pose {k} is not finite or its quaternion is zero")
        order = np.argsort(t, kind="stable")
        self.times, self.what = t[order], what
        self.translation = np.asarray(translation, dtype=np.float64).reshape(-1, 3)[order]
        self.quaternion = q[order] / norm[order, None]

    def at(self, times: np.ndarray, tolerance: float) -> np.ndarray:
        """(M, 4, 4) at `times`; a time more than `tolerance` s outside the track is an error."""
        at = np.asarray(times, dtype=np.float64)
        t = self.times
        out_of = (at < t[0] - tolerance) | (at > t[-1] + tolerance)
        if np.any(out_of):
            k = int(np.flatnonzero(out_of)[0])
            raise UnalignedTimestampsError(
                f"{self.what}: no pose within {tolerance * 1e3:.0f} ms of t = {at[k]:.3f} s (frame {k}); poses "
                f"span {t[0]:.3f}..{t[-1]:.3f} s")
        if len(t) == 1:
            return transforms(np.repeat(self.translation, len(at), 0), np.repeat(self.quaternion, len(at), 0))
        hi = np.clip(np.searchsorted(t, at, side="right"), 1, len(t) - 1)
        lo = hi - 1
        span = t[hi] - t[lo]
        a = np.clip(np.where(span > 0, (at - t[lo]) / np.where(span > 0, span, 1.0), 0.0), 0.0, 1.0)
        trans = self.translation[lo] * (1 - a)[:, None] + self.translation[hi] * a[:, None]
        return transforms(trans, slerp(self.quaternion[lo], self.quaternion[hi], a))


def slerp(q0: np.ndarray, q1: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Spherical interpolation of (M, 4) unit quaternions at fractions `a` (M,), the short way round."""
    dot = np.sum(q0 * q1, axis=1)
    q1 = np.where(dot[:, None] < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    near = theta < 1e-6
    s = np.where(near, 1.0, np.sin(theta))
    w0 = np.where(near, 1 - a, np.sin((1 - a) * theta) / s)
    w1 = np.where(near, a, np.sin(a * theta) / s)
    q = w0[:, None] * q0 + w1[:, None] * q1
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def _tf_fields(tr: Any) -> tuple[str, str, np.ndarray, np.ndarray]:
    t, r = tr.transform.translation, tr.transform.rotation
    return (str(tr.header.frame_id).lstrip("/"), str(tr.child_frame_id).lstrip("/"),
            np.array([t.x, t.y, t.z]), np.array([r.x, r.y, r.z, r.w]))


class TfTree:
    """The parent -> child transforms of ``/tf`` (moving, sampled per time) and ``/tf_static`` (fixed)."""

    def __init__(self) -> None:
        self.parent: dict[str, str] = {}
        self._samples: dict[str, list[tuple[float, np.ndarray, np.ndarray]]] = {}
        self._static: dict[str, tuple[np.ndarray, np.ndarray]] = {}
        self._tracks: dict[str, PoseTrack] = {}

    def add(self, transform: Any, time: float | None = None, static: bool = False, where: str = "/tf") -> None:
        """One ``geometry_msgs/TransformStamped``, at `time` (default: its header stamp)."""
        parent, child, t, q = _tf_fields(transform)
        if self.parent.setdefault(child, parent) != parent:
            raise WrongEncodingError(f"{where}: frame {child!r} has two parents, {self.parent[child]!r} and {parent!r}")
        if static:
            self._static[child] = (t, q)
        else:
            stamp = transform.header.stamp
            self._samples.setdefault(child, []).append(
                (float(stamp.sec) + 1e-9 * float(stamp.nanosec) if time is None else float(time), t, q))
        self._tracks.pop(child, None)

    def add_messages(self, messages: Iterable[tuple[float | None, Any]], static: bool, where: str) -> None:
        for time, msg in messages:
            for tr in msg.transforms:
                self.add(tr, time, static, where)

    @property
    def frames(self) -> list[str]:
        return sorted(set(self.parent) | set(self.parent.values()))

    def _ancestors(self, frame: str) -> list[str]:
        chain = [frame]
        while chain[-1] in self.parent:
            chain.append(self.parent[chain[-1]])
            if len(chain) > 1000:
                raise WrongEncodingError(f"tf: the frames above {frame!r} form a loop")
        return chain

    def _edge(self, child: str, times: np.ndarray, tolerance: float) -> np.ndarray:
        """T_parent_child at `times` (M, 4, 4)."""
        if child in self._static:
            t, q = self._static[child]
            return np.broadcast_to(transforms(t, q)[0], (len(times), 4, 4))
        if child not in self._tracks:
            s = self._samples[child]
            self._tracks[child] = PoseTrack([x[0] for x in s], np.stack([x[1] for x in s]), np.stack([x[2] for x in s]),
                                            f"tf {self.parent[child]} -> {child}")
        return self._tracks[child].at(times, tolerance)

    def lookup(self, base: str, target: str, times: np.ndarray, tolerance: float) -> np.ndarray:
        """T_base_target (M, 4, 4) at `times`: the chain through the frames' common ancestor."""
        base, target = base.lstrip("/"), target.lstrip("/")
        up_t, up_b = self._ancestors(target), self._ancestors(base)
        common = next((f for f in up_t if f in up_b), None)
        known = set(self.frames)
        if base != target and (common is None or base not in known or target not in known):
            raise MissingTopicError(f"tf: no chain from {base!r} to {target!r} (frames in the bag: "
                                    f"{', '.join(self.frames) or 'none'})")
        times = np.asarray(times, dtype=np.float64)

        def down(path: list[str]) -> np.ndarray:  # T_common_frame, composing parent -> child edges
            T = np.broadcast_to(np.eye(4), (len(times), 4, 4))
            for child in reversed(path[: path.index(common)]):
                T = T @ self._edge(child, times, tolerance)
            return T

        return np.linalg.inv(down(up_b)) @ down(up_t)


def pose_of(msg: Any, msgtype: str, where: str) -> tuple[np.ndarray, np.ndarray]:
    """Translation and quaternion of a PoseStamped, TransformStamped, Odometry or Pose message."""
    if msgtype.endswith("TransformStamped"):
        _, _, t, q = _tf_fields(msg)
        return t, q
    pose = msg
    for _ in range(2):  # PoseStamped.pose, Odometry.pose.pose, PoseWithCovarianceStamped.pose.pose
        if hasattr(pose, "pose"):
            pose = pose.pose
    if hasattr(pose, "position") and hasattr(pose, "orientation"):
        p, r = pose.position, pose.orientation
        return np.array([p.x, p.y, p.z]), np.array([r.x, r.y, r.z, r.w])
    raise WrongEncodingError(f"{where}: a {msgtype} carries no pose; use PoseStamped, TransformStamped or Odometry")


__all__ = ["PoseTrack", "TfTree", "pose_of", "quaternion_matrix", "slerp", "transforms"]
