"""Real demonstrations into our zarr: the :class:`Recorder` (live, step by step), :func:`write_dataset`
(what every importer calls) and :func:`rebuild_clouds` (another crop, voxel or point count later).

Beside the clouds a dataset keeps what they were made from: ``data/depth`` (raw uint16), ``data/extrinsics``
(``T_base_cam`` per step), ``data/timestamp``, optional ``data/rgb``, and the attributes ``camera_config`` and
``camera_config_hash``. Every write is atomic: `write_zarr` and a recording's first episode go to a
temporary directory renamed into place, and later episodes are committed by one metadata write, so a failed
import or an interrupted recording never leaves a partial dataset.
"""

from __future__ import annotations

import collections
import dataclasses
import math
import os
import shutil
import sys
import threading
import time
import warnings
import weakref
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ..data.replay_buffer import RECORDED_FORMAT as FORMAT
from .camera import CameraConfig
from .cloud import depth_to_cloud
from .errors import EmptyCropError, RealDataError, WrongEncodingError


def frame_cloud(camera: CameraConfig, depth: np.ndarray, T_base_cam: np.ndarray | None = None,
                rgb: np.ndarray | None = None, where: str = "frame") -> np.ndarray:
    """One depth frame's cloud (P, 3|6); an empty crop is an error naming `where`, not a zero cloud."""
    cloud = depth_to_cloud(depth, camera, T_base_cam=T_base_cam, rgb=rgb, warn=False)
    if cloud.num_cropped == 0:
        raise EmptyCropError(
            f"{where}: no point inside the crop box {camera.crop.to_list() if camera.crop else None} "
            f"({cloud.num_valid} valid depth pixels): check the crop and T_base_cam")
    return cloud.points


def episode_clouds(camera: CameraConfig, depth: np.ndarray, extrinsics: np.ndarray | None = None,
                   rgb: np.ndarray | None = None, where: str = "episode") -> np.ndarray:
    """Clouds (L, P, 3|6) of one episode's depth frames; an empty crop names the frame."""
    return np.stack([frame_cloud(camera, depth[t], None if extrinsics is None else extrinsics[t],
                                 None if rgb is None else rgb[t], f"{where}, frame {t}") for t in range(len(depth))])


def episode_columns(ep: Mapping[str, np.ndarray], camera: CameraConfig, i: int, use_rgb: bool
                    ) -> dict[str, np.ndarray]:
    """One episode's arrays as the dataset stores them, checked; its clouds made unless it brings them."""
    depth = np.asarray(ep["depth"])
    if depth.dtype != np.uint16 or depth.ndim != 3:
        raise WrongEncodingError(f"episode {i}: depth must be (L, H, W) uint16, got {depth.dtype} {depth.shape}")
    camera.intrinsics.check_frame(depth.shape[1:], f"episode {i}'s depth frames")
    n = len(depth)
    state, action = np.asarray(ep["state"], np.float32), np.asarray(ep["action"], np.float32)
    if len(state) != n or len(action) != n:
        raise RealDataError(f"episode {i}: {n} depth frames but {len(state)} states and {len(action)} actions")
    ext = np.asarray(ep["extrinsics"], np.float64) if "extrinsics" in ep else np.broadcast_to(camera.extrinsics, (n, 4, 4))
    rgb = np.asarray(ep["rgb"], np.uint8) if use_rgb else None
    clouds = ep.get("point_cloud")  # the Recorder computes each episode's clouds once
    cols = {"point_cloud": clouds if clouds is not None else episode_clouds(camera, depth, ext, rgb, f"episode {i}"),
            "state": state, "action": action,
            "timestamp": np.asarray(ep.get("timestamp", np.arange(n, dtype=np.float64)), np.float64),
            "depth": depth, "extrinsics": np.array(ext)}
    if use_rgb:
        cols["rgb"] = rgb
    return cols


def check_same_camera(path: str | os.PathLike, attrs: Mapping[str, Any], camera: CameraConfig) -> None:
    """A dataset's clouds come from one camera: episodes added to it must be recorded with the same config."""
    stored = attrs.get("camera_config_hash")
    if stored != camera.hash():
        raise RealDataError(f"{path} was recorded with camera {stored}, not {camera.hash()}: add episodes with "
                            f"the same camera config, or record into another dataset")


def append_episode(path: str | os.PathLike, episode: Mapping[str, np.ndarray], camera: CameraConfig) -> int:
    """Add one episode to a recorded dataset in place; returns its index.

    The data arrays grow first and ``meta/episode_ends`` last: that write is the commit. Steps a crash
    leaves past the last episode end are ignored by readers (``ReplayBuffer.load``) and overwritten by the
    next append. zarr writes every chunk file whole (a temporary file renamed), so the committed steps
    sharing a chunk with the new ones are never half-written.
    """
    import zarr

    root = zarr.open_group(str(path), mode="r+")
    check_same_camera(path, root.attrs, camera)
    data, ends_arr = root["data"], root["meta/episode_ends"]
    ends = np.asarray(ends_arr[...])
    n = int(ends[-1])
    names = sorted(name for name, _ in data.arrays())
    if ("rgb" in names) != ("rgb" in episode):
        raise RealDataError(f"{path} {'stores' if 'rgb' in names else 'has no'} rgb and the new episode "
                            f"{'has none' if 'rgb' in names else 'has it'}: every episode needs rgb, or none")
    cols = episode_columns(episode, camera, len(ends), use_rgb="rgb" in names)
    if sorted(cols) != names:
        raise RealDataError(f"{path} stores {', '.join(names)}; the new episode has {', '.join(sorted(cols))}")
    for name in names:  # every check before the first write
        if cols[name].shape[1:] != data[name].shape[1:]:
            raise RealDataError(f"{path}: data/{name} holds steps of shape {data[name].shape[1:]}, the new "
                                f"episode's are {cols[name].shape[1:]}")
    length = len(cols["depth"])
    for name in names:
        arr, new = data[name], np.ascontiguousarray(cols[name]).astype(data[name].dtype, copy=False)
        arr.resize((n + length, *arr.shape[1:]))
        arr[n:] = new
    ends_arr.resize((len(ends) + 1,))
    ends_arr[len(ends)] = n + length  # the commit
    root.attrs["episode_lengths"] = [int(x) for x in np.diff(np.concatenate([[0], ends, [n + length]]))]
    return len(ends)


def write_dataset(out: str | os.PathLike, episodes: Sequence[Mapping[str, np.ndarray]], camera: CameraConfig,
                  attrs: Mapping[str, Any] | None = None, *, overwrite: bool = False,
                  keep_depth: bool = True) -> Path:
    """Episodes of ``depth`` (L, H, W) uint16, ``state`` (L, S), ``action`` (L, A) and optionally
    ``timestamp`` (L,), ``rgb`` (L, H, W, 3), ``extrinsics`` (L, 4, 4) -> a dataset at `out`, atomically."""
    from ..data.replay_buffer import write_zarr

    if not episodes:
        raise RealDataError("no episodes to write")
    target = Path(out)
    if target.exists() and not overwrite:
        raise ValueError(f"{target} already exists; pass --overwrite to replace it")
    use_rgb = all("rgb" in e for e in episodes)
    columns: dict[str, list[np.ndarray]] = {}
    for i, ep in enumerate(episodes):
        for k, v in episode_columns(ep, camera, i, use_rgb).items():
            columns.setdefault(k, []).append(v)
    data = {k: np.concatenate(v) for k, v in columns.items()}
    if not keep_depth:
        data.pop("depth")
    ends = np.cumsum([len(e["depth"]) for e in episodes])
    meta = dataset_meta(camera, use_rgb, [int(len(e["depth"])) for e in episodes], attrs)
    return write_zarr(target, data, ends, meta, overwrite=overwrite)


def dataset_meta(camera: CameraConfig, use_rgb: bool, lengths: Sequence[int],
                 attrs: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The attributes of a recorded dataset: one place, so a recording and an import describe data alike."""
    return {
        "format": FORMAT, "frame": "base", "num_points": camera.num_points,
        "point_cloud_channels": "xyzrgb" if use_rgb else "xyz", "fps": camera.fps,
        "crop_box": camera.crop.to_list() if camera.crop is not None else None,
        **camera.attrs(), "episode_lengths": [int(n) for n in lengths], **dict(attrs or {}),
    }


class RecorderError(RealDataError):
    """The Recorder's background writer could not save an episode (raised on the control thread's next call)."""


class RecorderFullError(RecorderError):
    """``add`` found the writer's queue full for longer than ``block_timeout``: the frame was not recorded."""


_CHUNK_BYTES = 1 << 20  # a recording's chunks hold at most ~1 MiB of one array: one 848x480 depth frame each
_ENDS_CHUNK = 1024  # episode ends share one chunk file, so the commit rewrites one small file
_GROW_STEPS = 256  # how far ahead of the written steps a write handle reaches (the metadata on disk does not)


def _chunk_steps(step_shape: tuple[int, ...], dtype: np.dtype) -> int:
    """Steps per chunk: the writer holds one chunk of each array, so a frame-sized array gets one step."""
    from ..data.replay_buffer import CHUNK_STEPS

    step_bytes = max(1, int(np.prod(step_shape, dtype=np.int64)) * np.dtype(dtype).itemsize)
    return int(min(CHUNK_STEPS, max(1, _CHUNK_BYTES // step_bytes)))


def _write_handle(arr: Any, steps: int) -> Any:
    """The same array on disk as seen with `steps` steps, without writing its metadata: chunks past the
    stored shape are written through it and stay invisible to readers until a resize commits them."""
    import zarr
    from zarr.core.array import AsyncArray

    meta = dataclasses.replace(arr.metadata, shape=(steps, *arr.shape[1:]))
    return zarr.Array(AsyncArray(meta, arr.store_path, dataclasses.replace(arr.config, write_empty_chunks=True)))


class _Column:
    """One ``data/`` array being extended: it buffers one chunk (chunk-sized writes never read back a
    chunk) and writes through a handle longer than the array, so nothing shows until the commit."""

    def __init__(self, arr: Any) -> None:
        self.arr, self.chunk = arr, int(arr.chunks[0])
        self.buf: np.ndarray | None = None
        self.buf_start = self.count = 0
        self._handle: Any = None

    def _writer(self, end: int) -> Any:
        if self._handle is None or self._handle.shape[0] < end:
            reach = -(-(end + _GROW_STEPS) // self.chunk) * self.chunk
            self._handle = _write_handle(self.arr, reach)
        return self._handle

    def put(self, index: int, value: np.ndarray) -> None:
        if self.chunk == 1:  # a frame: written from the queued array itself, no copy
            self._writer(index + 1)[index:index + 1] = value[None]
            return
        if self.count and index != self.buf_start + self.count:
            self.flush()
        if not self.count:
            if self.buf is None:
                self.buf = np.empty((self.chunk, *self.arr.shape[1:]), self.arr.dtype)
            self.buf_start = index
        self.buf[self.count] = value
        self.count += 1
        if (index + 1) % self.chunk == 0:
            self.flush()

    def flush(self) -> None:
        if self.count:
            start, end = self.buf_start, self.buf_start + self.count
            self._writer(end)[start:end] = self.buf[:self.count]
        self.count = 0

    def drop(self) -> None:
        self.count = 0

    def commit(self, steps: int) -> None:
        """Make the array `steps` long: one metadata write (chunks past it, if it shrinks, are deleted)."""
        self.flush()
        if self.arr.shape[0] != steps:
            self.arr.resize((steps, *self.arr.shape[1:]))
        self._handle = None


@dataclasses.dataclass
class _Item:
    kind: str  # "frame", "end", "discard" or "stop"
    token: int = -1  # which episode attempt (the control thread's count)
    frame: int = -1
    step: dict[str, Any] | None = None
    dropped: int = 0
    report: bool = False  # a stop with nobody left to raise errors to: the writer prints them


class _Channel:
    """A FIFO where only frames count against the bound (an end or discard marker never waits), and a
    frame counts until the writer is done with it: `held` is the number of frames in memory."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self.items: collections.deque[_Item] = collections.deque()
        self.cond = threading.Condition()
        self.held = self.peak = self.unfinished = 0

    def put(self, item: _Item, timeout: float | None = None) -> bool:
        with self.cond:
            if item.kind == "frame":
                if self.held >= self.capacity and (timeout == 0 or not self.cond.wait_for(
                        lambda: self.held < self.capacity, timeout)):
                    return False
                self.held += 1
                self.peak = max(self.peak, self.held)
            self.items.append(item)
            self.unfinished += 1
            self.cond.notify_all()
            return True

    def get(self, timeout: float) -> _Item | None:
        with self.cond:
            if not self.cond.wait_for(lambda: self.items, timeout):
                return None
            return self.items.popleft()

    def done(self, item: _Item) -> None:
        with self.cond:
            self.unfinished -= 1
            self.held -= item.kind == "frame"
            self.cond.notify_all()

    def join(self, timeout: float | None) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: self.unfinished == 0, timeout)


class _Writer:
    """The Recorder's background half: clouds, chunk writes and commits, one item at a time. It holds no
    reference to the Recorder, so a recorder dropped without ``close()`` is collected (and then joined)."""

    def __init__(self, out: Path, camera: CameraConfig, attrs: dict[str, Any], overwrite: bool, resume: bool,
                 channel: _Channel) -> None:
        self.out, self.camera, self.attrs, self.overwrite, self.channel = out, camera, attrs, overwrite, channel
        self.on_disk = resume and out.exists()  # episodes are appended to `out` (else the first creates it)
        self.lock = threading.Lock()
        self.errors: list[tuple[int, RecorderError]] = []  # (token, error) until the control thread takes them
        self.saved = 0  # episodes committed on disk
        self.steps = 0  # steps committed on disk
        self.lengths: list[int] = []
        self.dropped: list[int] = []
        self.root: Any = None
        self.tmp: Path | None = None  # the first episode's directory, renamed into place at its commit
        self.cols: dict[str, _Column] = {}
        self.ends: _Column | None = None
        self.token: int | None = None  # the episode being written
        self.count = 0
        self.failed: set[int] = set()
        if self.on_disk:
            self._open()

    # -- the loop ----------------------------------------------------------------------------------------
    def run(self) -> None:
        main, report = threading.main_thread(), False
        while True:
            item = self.channel.get(timeout=0.2)
            if item is None:
                if not main.is_alive():  # the program is ending: everything queued has been written
                    report = True
                    break
                continue
            try:
                if item.kind == "stop":
                    report = item.report
                    break
                self._process(item)
            except BaseException as err:  # noqa: BLE001 - every failure goes to the control thread
                self._fail(item, err)
            finally:
                self.channel.done(item)
                item = None  # no frame stays referenced while waiting
        self._release()
        _RUNNING.pop(id(threading.current_thread()), None)
        with self.lock:
            left = [e for _, e in self.errors] if report else []
        for err in left:  # nobody will call again: say it rather than lose it
            print(f"mamba_policy.real.Recorder: {err}", file=sys.stderr)

    def _process(self, item: _Item) -> None:
        if item.token in self.failed:
            if item.kind != "frame":
                self.failed.discard(item.token)
            return
        if item.kind == "frame":
            self._frame(item)
        elif item.kind == "end":
            self._commit(item)
        elif item.kind == "discard" and item.token == self.token:
            self._abandon()

    def _frame(self, item: _Item) -> None:
        step = item.step
        if item.token != self.token:
            if self.count:  # an episode neither ended nor discarded: never shown, as a discard
                self._abandon()
            self.token, self.count = item.token, 0
        where = f"{self.out}: episode {self.saved}, frame {item.frame}"
        ext = self.camera.extrinsics if step["extrinsics"] is None else step["extrinsics"]
        cols = {"point_cloud": frame_cloud(self.camera, step["depth"], ext, step.get("rgb"), where),
                "extrinsics": ext, **{k: v for k, v in step.items() if k != "extrinsics"}}
        if self.root is None:
            self._open(cols)
        if sorted(cols) != sorted(self.cols):
            raise RealDataError(f"{where}: the dataset stores {', '.join(sorted(self.cols))}; the frame has "
                                f"{', '.join(sorted(cols))}")
        index = self.steps + self.count
        for name, col in self.cols.items():
            col.put(index, np.asarray(cols[name]))
        self.count += 1

    def _commit(self, item: _Item) -> None:
        if item.token != self.token or not self.count:
            return
        n = self.steps + self.count
        for col in self.cols.values():
            col.commit(n)  # the data first: a kill here leaves a tail that readers skip
        lengths, dropped = [*self.lengths, self.count], [*self.dropped, item.dropped]
        self.ends.put(self.saved, np.int64(n))
        self.ends.commit(self.saved + 1)  # the commit: one metadata write
        from ..data.replay_buffer import _jsonable

        if self.tmp is not None:
            self.root.attrs.update(_jsonable(dataset_meta(self.camera, "rgb" in self.cols, lengths, {
                **self.attrs, "dropped_frames": dropped})))
            from ..data.replay_buffer import check_replaceable
            from ..fileio import replace_dir

            try:
                check_replaceable(self.out, self.overwrite)  # something may have appeared there since
            except ValueError as err:  # keep the episode where the user can find it
                kept = self.out.with_name(f"{self.out.name}.unsaved-{os.getpid()}-{time.time_ns() % 10**9}")
                os.replace(self.tmp, kept)
                self.tmp, self.root, self.cols, self.ends = None, None, {}, None
                raise RecorderError(f"{self.out}: episode 0 was not put in place: {err}; it is kept, complete, "
                                    f"at {kept}") from err
            replace_dir(self.tmp, self.out)
            self.tmp, self.root, self.cols, self.ends = None, None, {}, None  # reopened at the target
            self.on_disk = True
        else:
            self.root.attrs.update({"episode_lengths": lengths, "dropped_frames": dropped})
        with self.lock:
            self.saved, self.steps = self.saved + 1, n
        self.lengths, self.dropped, self.token, self.count = lengths, dropped, None, 0

    def _abandon(self) -> None:
        """Forget the episode being written: its chunks past the committed end are never shown."""
        for col in self.cols.values():
            col.drop()
        if self.tmp is not None:
            shutil.rmtree(self.tmp, ignore_errors=True)
            self.tmp, self.root, self.cols, self.ends = None, None, {}, None
        self.token, self.count = None, 0

    def _fail(self, item: _Item, err: BaseException) -> None:
        index = self.saved
        if item.kind != "end":
            self.failed.add(item.token)
        what = f"frame {item.frame}" if item.kind == "frame" else item.kind
        try:
            self._abandon()
            self.root, self.cols, self.ends = None, {}, None  # reopened from what the disk says
        except BaseException:  # noqa: BLE001 - the first error is the one to report
            pass
        if isinstance(err, RecorderError):  # already says what became of the episode
            error = err
        else:
            message = str(err) if isinstance(err, RealDataError) and str(self.out) in str(err) else (
                f"{self.out}: episode {index}, {what}: {type(err).__name__}: {err}")
            intact = f" (the {index} before it are intact)" if index else ""
            error = RecorderError(f"{message}; episode {index} was not saved{intact}")
            error.__cause__ = err
        with self.lock:
            self.errors.append((item.token, error))

    # -- the dataset ---------------------------------------------------------------------------------------
    def _open(self, first: Mapping[str, Any] | None = None) -> None:
        """Open the dataset at `out`, or start the first episode's temporary one from its first step."""
        import zarr

        if self.on_disk:
            root = zarr.open_group(str(self.out), mode="r+")
            ends = np.asarray(root["meta/episode_ends"][...], np.int64)
            with self.lock:
                self.saved, self.steps = len(ends), int(ends[-1]) if len(ends) else 0
            self.lengths = [int(x) for x in np.diff(np.concatenate([[0], ends]))]
            old = root.attrs.get("dropped_frames")
            self.dropped = list(old) if isinstance(old, list) and len(old) == len(ends) else [0] * len(ends)
            self.cols = {name: _Column(arr) for name, arr in root["data"].arrays()}
            self.ends, self.root = _Column(root["meta/episode_ends"]), root
            return
        from zarr.codecs import BloscCodec

        from ..fileio import recover_leftovers, temp_dir_beside

        recover_leftovers(self.out)
        self.tmp = temp_dir_beside(self.out)
        root = zarr.open_group(str(self.tmp), mode="w", zarr_format=3)
        # write_zarr's codec at level 1: the writer compresses in real time, and level 3 takes much more CPU
        # for slightly smaller depth
        codec = BloscCodec(cname="zstd", clevel=1, shuffle="bitshuffle")
        data = root.create_group("data")
        for name, value in first.items():
            value = np.asarray(value)
            data.create_array(name, shape=(0, *value.shape), dtype=value.dtype,
                              chunks=(_chunk_steps(value.shape, value.dtype), *value.shape),
                              compressors=codec, config={"write_empty_chunks": True})
        ends = root.create_group("meta").create_array("episode_ends", shape=(0,), dtype=np.int64,
                                                      chunks=(_ENDS_CHUNK,), compressors=codec,
                                                      config={"write_empty_chunks": True})
        self.cols = {name: _Column(arr) for name, arr in data.arrays()}
        self.ends, self.root = _Column(ends), root
        self.lengths, self.dropped = [], []

    def _release(self) -> None:
        if self.tmp is not None:  # a first episode never ended: nothing of it was ever a dataset
            shutil.rmtree(self.tmp, ignore_errors=True)
            self.tmp = None


def _stop(channel: _Channel, thread: threading.Thread) -> None:
    """A Recorder collected without close(), or a program ending: finish what was queued, as a file does."""
    if thread.is_alive():
        channel.put(_Item("stop", report=True))
    if thread is not threading.current_thread():
        thread.join()


_RUNNING: dict[int, tuple[_Channel, threading.Thread]] = {}  # writers not yet stopped
_HOOKED: list[bool] = []


def _finish_all() -> None:
    for channel, thread in list(_RUNNING.values()):
        _stop(channel, thread)


def _hook_exit() -> None:
    """At exit, the thread pools zarr writes through refuse work before non-daemon threads are joined:
    the writers finish first (threading's exit hooks run newest first, so ours is registered after theirs)."""
    if not _HOOKED:
        import concurrent.futures.thread  # noqa: F401 - registers its own hook first

        register = getattr(threading, "_register_atexit", None)
        if register is not None:
            register(_finish_all)
        _HOOKED.append(True)


class Recorder:
    """Records demonstrations step by step: ``add(depth, state, action, timestamp[, rgb, T_base_cam])``
    per control step, ``end_episode()`` after each demo (``discard_episode()`` drops a failed one),
    ``close()`` (or a ``with`` block) at the end.

    The control thread only checks and copies each frame (once) into a bounded queue; a background
    writer makes its cloud and writes it into the dataset as it comes, so ``end_episode()`` returns at
    once and neither memory nor any call's time grows with the episode or the number of episodes. What
    is in memory is the frames queued (``queue_size`` at most) plus one chunk of each array and one
    cloud's working memory in the writer. ``flush()`` waits until everything queued is on disk.

    On disk nothing changes shape until an episode's commit (one metadata write): the first episode is
    written in a temporary directory renamed into place, later ones past the last episode end, so a
    crash loses at most the episode in progress and the dataset stays readable. ``resume=True`` adds
    episodes to an existing recording made with the same camera.

    A full queue (a disk or a machine that cannot keep up) is handled as ``on_full`` says: ``"block"``
    (the default) waits up to ``block_timeout`` seconds, then raises :class:`RecorderFullError`
    with the frame not recorded; ``"drop"`` drops the frame and counts it (``dropped``, and per episode
    in the dataset's ``dropped_frames`` attribute). The default never drops a frame silently: a gap in an
    episode misaligns it with what the robot did, a late control tick shows in the loop's own timing.

    An error in the writer (a frame whose crop is empty, a full disk) loses that episode only, and is
    raised by the next call on the control thread, naming the episode and frame: that call did nothing
    else (call it again), except ``flush()`` and ``close()``, which finish first.
    """

    def __init__(self, out: str | os.PathLike, camera: CameraConfig, attrs: Mapping[str, Any] | None = None,
                 *, overwrite: bool = False, resume: bool = False, queue_size: int = 60,
                 on_full: str = "block", block_timeout: float | None = 0.5) -> None:
        self.out = Path(out)
        if overwrite and resume:
            raise ValueError("overwrite=True replaces a recording and resume=True adds to it: choose one")
        if on_full not in ("block", "drop"):
            raise ValueError(f"on_full must be 'block' or 'drop', got {on_full!r}")
        if not (isinstance(queue_size, int) and queue_size >= 1):
            raise ValueError(f"queue_size must be a positive number of frames, got {queue_size!r}")
        if block_timeout is not None and not block_timeout >= 0:
            raise ValueError(f"block_timeout must be >= 0 seconds or None (wait forever), got {block_timeout}")
        import zarr.codecs  # noqa: F401 - imported here, not by the writer on the first frame (which waits)
        import zarr.core.array  # noqa: F401

        self.camera, self.attrs = camera, dict(attrs or {})
        self.on_full, self.block_timeout = on_full, block_timeout
        self.n_episodes = 0
        self.dropped = 0
        self._schema: dict[str, tuple[tuple[int, ...], bool]] | None = None  # state/action sizes, rgb or not
        if self.out.exists():
            if resume:
                self._schema = self._resume_schema()
            elif not overwrite:
                raise ValueError(f"{self.out} already exists; pass overwrite=True to replace it or resume=True "
                                 f"to add episodes to it")
            else:
                from ..data.replay_buffer import check_replaceable

                check_replaceable(self.out, overwrite)
        self._channel = _Channel(queue_size)
        self._writer = _Writer(self.out, camera, self.attrs, overwrite, resume, self._channel)
        self.n_episodes = self._writer.saved
        self._ended: set[int] = set()  # episodes ended and not yet known saved: an error takes one back
        self._thread = threading.Thread(target=self._writer.run, name=f"Recorder writer {self.out.name}")
        _hook_exit()
        _RUNNING[id(self._thread)] = (self._channel, self._thread)
        self._thread.start()
        self._closed = False
        self._stopper = weakref.finalize(self, _stop, self._channel, self._thread)
        self._token = 0
        self._steps = 0
        self._last_time: float | None = None
        self._episode_dropped = 0

    def _resume_schema(self) -> dict[str, tuple[tuple[int, ...], bool]]:
        from ..data.replay_buffer import ReplayBuffer

        buf = ReplayBuffer.load(self.out, keys=["state", "action"])
        check_same_camera(self.out, buf.attrs, self.camera)
        import zarr

        names = sorted(name for name, _ in zarr.open_group(str(self.out), mode="r")["data"].arrays())
        want = sorted(["point_cloud", "state", "action", "timestamp", "depth", "extrinsics"]
                      + (["rgb"] if "rgb" in names else []))
        if names != want:
            raise RealDataError(f"{self.out} stores {', '.join(names)}; a recording adds {', '.join(want)}")
        return {"state": (buf.data["state"].shape[1:], False), "action": (buf.data["action"].shape[1:], False),
                "rgb": ((), "rgb" in names)}

    # -- the control thread ------------------------------------------------------------------------------
    def add(self, depth: np.ndarray, state: np.ndarray, action: np.ndarray, timestamp: float,
            rgb: np.ndarray | None = None, T_base_cam: np.ndarray | None = None) -> bool:
        """Queue one step; False when ``on_full="drop"`` dropped it (counted). Checks everything it can
        here, so a bad frame is refused at once, naming the episode, frame and field."""
        self._check()
        where = f"{self.out}: episode {self.n_episodes}, frame {self._steps}"
        depth = np.asarray(depth)
        if depth.dtype != np.uint16 or depth.ndim != 2:
            raise WrongEncodingError(f"{where}: the recorder stores raw (H, W) uint16 depth, got {depth.dtype} "
                                     f"{depth.shape}")
        self.camera.intrinsics.check_frame(depth.shape, f"{where}: depth")
        timestamp = float(timestamp)
        if not math.isfinite(timestamp):
            raise RealDataError(f"{where}: timestamp is {timestamp}")
        if self._last_time is not None and timestamp <= self._last_time:
            raise RealDataError(f"{where}: timestamps must increase: {timestamp} after {self._last_time}")
        step: dict[str, Any] = {"depth": depth.copy(), "timestamp": np.float64(timestamp), "extrinsics": None}
        for name, value in (("state", state), ("action", action)):
            arr = np.array(value, np.float32)  # a copy
            if arr.ndim != 1 or not np.isfinite(arr).all():
                raise RealDataError(f"{where}: {name} must be a finite 1-D vector, got {arr.shape} {arr.tolist()}"
                                    if arr.size <= 32 else f"{where}: {name} must be a finite 1-D vector")
            if self._schema is not None and arr.shape != self._schema[name][0]:
                raise RealDataError(f"{where}: {name} has {arr.size} values, the recording's have "
                                    f"{self._schema[name][0][0]}")
            step[name] = arr
        if T_base_cam is not None:
            T = np.array(T_base_cam, np.float64)
            if T.shape != (4, 4) or not np.isfinite(T).all():
                raise RealDataError(f"{where}: T_base_cam must be a finite 4x4 matrix, got shape {T.shape}")
            step["extrinsics"] = T
        if rgb is not None:
            colour = np.asarray(rgb)
            if colour.dtype != np.uint8 or colour.shape != (*depth.shape, 3):
                raise WrongEncodingError(f"{where}: rgb must be (H, W, 3) uint8 like the depth {depth.shape}, "
                                         f"got {colour.dtype} {colour.shape}")
            step["rgb"] = colour.copy()
        if self._schema is not None and self._schema["rgb"][1] != (rgb is not None):
            has = self._schema["rgb"][1]
            raise RealDataError(f"{where}: the recording {'stores' if has else 'has no'} rgb and this frame "
                                f"{'has none' if has else 'has it'}: every episode needs rgb, or none")
        ok = self._channel.put(_Item("frame", self._token, self._steps, step),
                               0 if self.on_full == "drop" else self.block_timeout)
        if not ok:
            if self.on_full == "drop":
                self.dropped += 1
                self._episode_dropped += 1
                self._last_time = timestamp
                return False
            raise RecorderFullError(
                f"{where}: not recorded: the writer is {self._channel.held} frames behind (queue_size) and made "
                f"no room in {self.block_timeout} s; the disk or the cloud computation cannot keep up. Use a "
                f"larger queue_size, a faster disk, or on_full='drop' to drop and count frames")
        if self._schema is None:
            self._schema = {"state": (step["state"].shape, False), "action": (step["action"].shape, False),
                            "rgb": ((), rgb is not None)}
        self._steps += 1
        self._last_time = timestamp
        return True

    @property
    def steps_in_episode(self) -> int:
        return self._steps

    @property
    def pending(self) -> int:
        """Frames in memory that the writer has not finished (at most ``queue_size``)."""
        return self._channel.held

    @property
    def peak_pending(self) -> int:
        return self._channel.peak

    @property
    def saved_episodes(self) -> int:
        """Episodes committed on disk so far (``n_episodes`` counts those still being written too)."""
        return self._writer.saved

    def discard_episode(self) -> None:
        self._check()
        if self._steps:
            self._channel.put(_Item("discard", self._token))
        self._next_episode()

    def end_episode(self) -> Path | None:
        """Close the episode; the writer commits it in the background (``flush()`` waits). An empty
        episode is ignored. Returns where the dataset is (or will be, for the first episode)."""
        self._check()
        if not self._steps:
            self._next_episode()
            return None
        self._channel.put(_Item("end", self._token, dropped=self._episode_dropped))
        self.n_episodes += 1
        self._ended.add(self._token)
        self._next_episode()
        return self.out

    def flush(self, timeout: float | None = None) -> None:
        """Wait until everything queued is written and every ended episode committed; raises the
        writer's errors. An episode in progress stays open."""
        if self._closed:
            return self._raise_errors()
        deadline = None if timeout is None else time.monotonic() + timeout
        while not self._channel.join(0.2 if deadline is None else max(0.0, min(0.2, deadline - time.monotonic()))):
            self._check_writer()
            if deadline is not None and time.monotonic() >= deadline:
                raise TimeoutError(f"{self.out}: the recorder's writer still had {self._channel.held} frames to "
                                   f"write after {timeout} s")
        self._raise_errors()

    def close(self, timeout: float | None = None) -> None:
        """Finish writing and stop the writer. Steps of an episode not ended are not saved (a warning)."""
        if self._closed:
            return
        if self._steps:
            warnings.warn(f"{self.out}: closing with {self._steps} steps of episode {self.n_episodes} not ended: "
                          f"they are not saved (call end_episode() first)", stacklevel=2)
            self._channel.put(_Item("discard", self._token))
            self._next_episode()
        self._channel.put(_Item("stop"))
        self._thread.join(timeout)
        if self._thread.is_alive():
            raise TimeoutError(f"{self.out}: the recorder's writer did not finish in {timeout} s")
        self._closed = True
        self._stopper.detach()
        self._raise_errors()

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def _next_episode(self) -> None:
        self._token += 1
        self._steps, self._last_time, self._episode_dropped = 0, None, 0

    def _check(self) -> None:
        if self._closed:
            raise RuntimeError(f"{self.out}: the recorder is closed")
        self._raise_errors()
        self._check_writer()

    def _check_writer(self) -> None:
        if not self._thread.is_alive():
            self._raise_errors()
            raise RecorderError(f"{self.out}: the recorder's writer has stopped (the program is ending?): "
                                f"{self._channel.held} queued frames were not written")

    def _raise_errors(self) -> None:
        with self._writer.lock:
            errors, self._writer.errors = self._writer.errors, []
        if not errors:
            return
        for token, _ in errors:
            if token == self._token:  # the episode in progress is lost: the next add starts a new one
                self._next_episode()
            elif token in self._ended:
                self.n_episodes -= 1
                self._ended.discard(token)
        first = errors[0][1]
        if len(errors) == 1:
            raise first
        raise RecorderError(f"{first} (and {len(errors) - 1} more: "
                            f"{'; '.join(str(e) for _, e in errors[1:])})") from first.__cause__


def rebuild_clouds(path: str | os.PathLike, out: str | os.PathLike | None = None, *, crop=None,
                   num_points: int | None = None, voxel: float | None | str = "keep", near: float | None = None,
                   far: float | None = None, overwrite: bool = False) -> Path:
    """Recompute ``data/point_cloud`` of a recorded or imported dataset from its raw depth with another
    crop / point count / voxel / near-far; writes `out` (or replaces `path` with `overwrite`)."""
    from ..data.replay_buffer import ReplayBuffer

    buf = ReplayBuffer.load(path)
    camera = CameraConfig.from_attrs(buf.attrs)
    if "depth" not in buf.data:
        raise RealDataError(f"{path} keeps no raw depth (data/depth): its clouds cannot be rebuilt")
    changes: dict[str, Any] = {}
    if crop is not None:
        changes["crop"] = crop
    if num_points is not None:
        changes["num_points"] = int(num_points)
    if voxel != "keep":
        changes["voxel"] = voxel
    if near is not None:
        changes["near"] = float(near)
    if far is not None:
        changes["far"] = float(far)
    camera = camera.replace(**changes)
    target = Path(out) if out is not None else Path(path)
    if target == Path(path) and not overwrite:
        raise ValueError(f"rebuilding in place replaces {path}; pass --overwrite (or --out another path)")
    episodes = []
    for i in range(buf.n_episodes):
        ep = buf.episode(i)
        episodes.append({k: ep[k] for k in ("depth", "state", "action", "timestamp", "extrinsics", "rgb") if k in ep})
    keep = {k: v for k, v in buf.attrs.items() if k not in ("camera_config", "camera_config_hash", "num_points",
                                                            "crop_box", "fps", "point_cloud_channels")}
    return write_dataset(target, episodes, camera, keep, overwrite=overwrite)


__all__ = ["FORMAT", "Recorder", "RecorderError", "RecorderFullError", "append_episode", "dataset_meta",
           "episode_clouds", "episode_columns", "frame_cloud", "rebuild_clouds", "write_dataset"]
