"""The Recorder at a robot's rate: 848x480 depth (+ 9-D state, 8-D action) added on a paced control loop.

A control thread ticks at --hz for --seconds, adds one frame per tick and ends an episode every
--episode-seconds; the Recorder's writer makes each frame's 1024-point cloud (5 mm voxel grid, the
tabletop camera of benchmarks/real_cloud.py) and writes it. Reported: frames dropped or refused (the goal
is none), the control thread's time in ``end_episode`` and in each ``add``, late ticks, how far the writer
fell behind, peak memory (tracemalloc, and the process's resident memory) against the frames held, and a
check that the dataset holds exactly the frames given. One-time costs (zarr's modules, the cloud's
per-camera ray cache) are paid before the measurement starts.

    python benchmarks/recorder.py                      # 60 s at 30 Hz, 6 episodes of 10 s
    python benchmarks/recorder.py --seconds 20         # a shorter run
    python benchmarks/recorder.py --on-full drop --queue 30 --json out.json
    python benchmarks/recorder.py --seconds 20 --tracemalloc   # the exact peak of traced memory
    python benchmarks/recorder.py --smoke --json out.json     # 1 s, two episodes: checks the script runs
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from real_cloud import scene  # noqa: E402 - the same synthetic tabletop

from mamba_policy.data.replay_buffer import ReplayBuffer  # noqa: E402
from mamba_policy.real import CameraConfig, CropBox, Intrinsics, pose_matrix  # noqa: E402
from mamba_policy.real.recorder import Recorder, RecorderFullError, frame_cloud  # noqa: E402
from mamba_policy.real.sources import DepthNoise  # noqa: E402

DISTINCT = 30  # distinct noisy frames, cycled (one second at 30 Hz)


def camera() -> CameraConfig:
    intr = Intrinsics(848, 480, 426.0, 426.0, 423.5, 239.5, 0.001)  # D455 depth at 848x480
    tilt = np.deg2rad(50.0)
    R = np.array([[1, 0, 0], [0, -np.sin(tilt), np.cos(tilt)], [0, -np.cos(tilt), -np.sin(tilt)]])
    T = pose_matrix(R, [0.0, 0.5 - 0.9 * np.cos(tilt), 0.9 * np.sin(tilt)])
    return CameraConfig(intr, T_base_cam=T, near=0.2, far=3.0, crop=CropBox((-0.6, 0.1, 0.005), (0.6, 0.9, 0.5)),
                        voxel=0.005, num_points=1024, too_few="error")


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def baseline(frames: list[np.ndarray], hz: float, seconds: float) -> dict[str, float]:
    """The paced loop with a frame copy in place of ``add``: the timing the machine gives without a writer."""
    period, copy_ms, late_ms = 1.0 / hz, [], []
    start = time.perf_counter() + 0.1
    for k in range(int(round(seconds * hz))):
        target = start + k * period
        now = time.perf_counter()
        if target > now:
            time.sleep(target - now)
        late_ms.append(max(0.0, time.perf_counter() - target) * 1e3)
        t0 = time.perf_counter()
        frames[k % len(frames)].copy()
        copy_ms.append((time.perf_counter() - t0) * 1e3)
    return {"seconds": seconds, "copy_ms_p50": float(np.median(copy_ms)),
            "copy_ms_p99": float(np.percentile(copy_ms, 99)), "copy_ms_max": float(np.max(copy_ms)), "late_ticks_over_5ms": int(np.sum(np.array(late_ms) > 5.0)),
            "ticks": len(late_ms), "late_max_ms": float(np.max(late_ms))}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--hz", type=float, default=30.0)
    p.add_argument("--episode-seconds", type=float, default=10.0)
    p.add_argument("--queue", type=int, default=60, help="Recorder queue_size (frames)")
    p.add_argument("--on-full", choices=["block", "drop"], default="block")
    p.add_argument("--block-timeout", type=float, default=0.5)
    p.add_argument("--tracemalloc", action="store_true",
                   help="also trace Python/numpy allocations (exact peak; slows every allocation, so the writer)")
    p.add_argument("--baseline-seconds", type=float, default=5.0,
                   help="first run the same loop without a recorder (a frame copy per tick): what the machine "
                        "itself does to the timing")
    p.add_argument("--out", help="keep the dataset here (default: a temporary directory, removed)")
    p.add_argument("--json", help="also write the numbers to this file")
    p.add_argument("--smoke", action="store_true", help="1 s at 30 Hz in two episodes, 0.2 s of baseline")
    args = p.parse_args()
    if args.smoke:
        args.seconds, args.episode_seconds, args.baseline_seconds = 1.0, 0.5, 0.2

    cam = camera()
    clean = scene(cam.intrinsics, cam.extrinsics)
    frames = [DepthNoise().apply(clean, np.random.default_rng(i)) for i in range(DISTINCT)]
    ticks = int(round(args.seconds * args.hz))
    per_episode = max(1, int(round(args.episode_seconds * args.hz)))
    period = 1.0 / args.hz
    work = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="recorder-bench-")) / "rec.zarr"

    # one-time costs outside the measurement: zarr's modules, and the cloud's per-camera ray cache
    import zarr.codecs  # noqa: F401
    import zarr.core.array  # noqa: F401

    frame_cloud(cam, frames[0], cam.extrinsics)
    rss0 = rss_bytes()
    base = baseline(frames, args.hz, args.baseline_seconds) if args.baseline_seconds > 0 else None
    if args.tracemalloc:
        tracemalloc.start()
    traced0 = tracemalloc.get_traced_memory()[0] if tracemalloc.is_tracing() else 0
    rec = Recorder(work, cam, {"task_id": "bench/recorder"}, overwrite=True, queue_size=args.queue,
                   on_full=args.on_full, block_timeout=args.block_timeout)
    add_ms, end_ms, late_ms, recorded = [], [], [], []
    refused, rss_peak = 0, rss0
    cpu0 = time.process_time()
    start = time.perf_counter() + 0.1
    for k in range(ticks):
        target = start + k * period
        now = time.perf_counter()
        if target > now:
            time.sleep(target - now)
        late_ms.append(max(0.0, time.perf_counter() - target) * 1e3)
        phase = 2 * np.pi * k / ticks
        state = np.sin(phase + np.arange(9)).astype(np.float32)
        action = np.cos(phase + np.arange(8)).astype(np.float32)
        t0 = time.perf_counter()
        try:
            if rec.add(frames[k % DISTINCT], state, action, timestamp=k * period):
                recorded.append(k)
        except RecorderFullError:
            refused += 1
        add_ms.append((time.perf_counter() - t0) * 1e3)
        if (k + 1) % per_episode == 0 or k == ticks - 1:
            t0 = time.perf_counter()
            rec.end_episode()
            end_ms.append((time.perf_counter() - t0) * 1e3)
        rss_peak = max(rss_peak, rss_bytes())
    wall = time.perf_counter() - start
    t0 = time.perf_counter()
    rec.close()
    close_s = time.perf_counter() - t0
    cpu_per_frame_ms = (time.process_time() - cpu0) / max(1, len(recorded)) * 1e3  # both threads, and zarr's
    rss_peak = max(rss_peak, rss_bytes())
    traced_peak = tracemalloc.get_traced_memory()[1] - traced0 if tracemalloc.is_tracing() else None
    tracemalloc.stop()

    buf = ReplayBuffer.load(work)
    assert buf.n_steps == len(recorded), (buf.n_steps, len(recorded))
    for i in np.linspace(0, len(recorded) - 1, 20).astype(int):  # the frames on disk are the frames given
        assert np.array_equal(buf.data["depth"][i], frames[recorded[i] % DISTINCT]), i
    disk = sum(f.stat().st_size for f in work.rglob("*") if f.is_file())
    frame_bytes = frames[0].nbytes + 9 * 4 + 8 * 4 + 8
    held = rec.peak_pending
    res = {
        "seconds": args.seconds, "hz": args.hz, "ticks": ticks, "episodes": buf.n_episodes,
        "recorded": len(recorded), "dropped": rec.dropped, "refused": refused,
        "queue_size": args.queue, "on_full": args.on_full, "peak_frames_held": held,
        "end_episode_ms": {"p50": float(np.median(end_ms)), "max": float(np.max(end_ms))},
        "add_ms": {"p50": float(np.median(add_ms)), "p99": float(np.percentile(add_ms, 99)),
                   "max": float(np.max(add_ms))},
        "late_ticks_over_5ms": int(np.sum(np.array(late_ms) > 5.0)), "late_max_ms": float(np.max(late_ms)),
        "loop_wall_s": wall, "close_s": close_s, "cpu_per_frame_ms": cpu_per_frame_ms,
        "frame_mb": frame_bytes / 1e6,
        "traced_peak_mb": None if traced_peak is None else traced_peak / 1e6,
        "rss_growth_peak_mb": (rss_peak - rss0) / 1e6,
        "disk_mb": disk / 1e6, "load_average": os.getloadavg()[0], "cpus": os.cpu_count(), "baseline": base,
    }
    if base:
        print(f"without a recorder ({base['seconds']:g} s, a frame copy a tick): copy p50 "
              f"{base['copy_ms_p50']:.2f} ms, p99 {base['copy_ms_p99']:.2f} ms, max {base['copy_ms_max']:.2f} ms; ticks late by over 5 ms: "
              f"{base['late_ticks_over_5ms']} of {base['ticks']} (max {base['late_max_ms']:.1f} ms)")
    print(f"{ticks} ticks at {args.hz:g} Hz ({args.seconds:g} s, {buf.n_episodes} episodes), 848x480 depth: "
          f"{len(recorded)} recorded, {rec.dropped} dropped, {refused} refused (on_full={args.on_full}, "
          f"queue {args.queue}); dataset verified")
    print(f"end_episode on the control thread: p50 {res['end_episode_ms']['p50']:.3f} ms, max "
          f"{res['end_episode_ms']['max']:.3f} ms; add: p50 {res['add_ms']['p50']:.2f} ms, p99 "
          f"{res['add_ms']['p99']:.2f} ms, max {res['add_ms']['max']:.2f} ms; ticks late by over 5 ms: "
          f"{res['late_ticks_over_5ms']} of {ticks} (max {res['late_max_ms']:.1f} ms)")
    traced = "" if traced_peak is None else (f"tracemalloc peak {traced_peak / 1e6:.1f} MB "
                                             f"(= {traced_peak / frame_bytes:.1f} frames of "
                                             f"{frame_bytes / 1e6:.3f} MB), ")
    print(f"writer: at most {held} frames behind; {ticks} ticks took {wall:.1f} s, close() {close_s:.2f} s more; "
          f"process CPU {cpu_per_frame_ms:.1f} ms a frame")
    print(f"memory: {traced}resident growth "
          f"{(rss_peak - rss0) / 1e6:.1f} MB; on disk {disk / 1e6:.1f} MB ({disk / max(1, buf.n_steps) / 1e6:.3f} "
          f"MB a step); load average {res['load_average']:.1f} on {res['cpus']} cores")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1))
    if not args.out:
        shutil.rmtree(work.parent, ignore_errors=True)


if __name__ == "__main__":
    main()
