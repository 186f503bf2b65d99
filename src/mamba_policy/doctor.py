"""`mamba-policy doctor`: diagnose the install and headless rendering, with a fix for each problem found."""

from __future__ import annotations

import importlib
import os
import platform
import sys
import time


def _check(name: str, fn):
    t0 = time.perf_counter()
    try:
        detail = fn()
        return True, name, f"{detail} ({(time.perf_counter() - t0) * 1e3:.0f} ms)"
    except Exception as err:  # report, never crash: this command exists to explain failures
        return False, name, f"{type(err).__name__}: {err}"


def _torch():
    import torch

    cuda = f", CUDA {torch.version.cuda} on {torch.cuda.get_device_name()}" if torch.cuda.is_available() else ", no GPU"
    return f"torch {torch.__version__}, {torch.get_num_threads()} threads{cuda}"


def _module(name: str):
    def fn():
        mod = importlib.import_module(name)
        return f"{name} {getattr(mod, '__version__', '')}".strip()

    return fn


def _mamba_ssm():
    try:
        from mamba_ssm.ops.selective_scan_interface import selective_scan_fn  # noqa: F401
    except Exception as err:
        return f"not available ({type(err).__name__}); the pure-PyTorch mixers are used (this is fine on CPU)"
    return "CUDA selective scan available"


def _viewer():
    """The 3-D viewer is optional: its absence is reported with the extra to install, never as a failure."""
    try:
        import rerun
    except ImportError:
        return "not installed; pip install 'mamba-policy[viz]' for mamba-policy view and eval --rerun"
    return f"rerun-sdk {rerun.__version__}: mamba-policy view, eval --rerun, runner telemetry"


def _families():
    from .policies import FAMILIES, policy_class

    return ", ".join(f"{name} ({policy_class(name).__name__})" for name in FAMILIES)


def _inference_backends():
    """Which deployment backends this install can run (all optional: the PyTorch one always works)."""
    from .bench import fast_backends, reduced_precision_modes

    backends, int8 = fast_backends("cpu"), bool(reduced_precision_modes("cpu"))
    if "openvino" in backends:
        import openvino

        devices = openvino.Core().available_devices
        if "CPU" not in devices:
            raise RuntimeError(f"openvino is installed but has no CPU plugin (devices: {devices})")
    missing = [b for b in ("onnx", "openvino") if b not in backends] + ([] if int8 else ["int8"])
    shown = [b + (" (+ int8 weights)" if b == "openvino" and int8 else "") for b in backends]
    hint = f"; pip install 'mamba-policy[{','.join(missing)}]' for the others" if missing else ""
    return "eval --inference " + " | ".join(shown) + hint


def _precision():
    """Whether bf16 is native here (avx512_bf16 or AMX on the CPU; a GPU's support) and the precision to train in."""
    from .precision import cpu_bf16, device_has_bf16, recommended_precision

    have = cpu_bf16()
    found = [f for f in ("avx512_bf16", "amx_bf16") if have[f]]
    cpu = (f"CPU has {' and '.join(found)}" + ("" if have["onednn_bf16"] else ", but oneDNN reports no bf16 kernels")
           if found else "CPU has no avx512_bf16 or AMX: bf16 would be emulated, slower than fp32")
    gpu = ""
    import torch

    if torch.cuda.is_available():
        gpu = f"; GPU {'has' if device_has_bf16('cuda') else 'has no'} bf16"
    device = "cuda" if torch.cuda.is_available() else "cpu"
    return (f"{cpu}{gpu}: recommended train.precision={recommended_precision(device)} "
            f"(batch-1 inference gains little from bf16: docs/efficiency.md, bf16)")


def _render():
    os.environ.setdefault("MUJOCO_GL", "egl")
    import mujoco
    import numpy as np

    xml = """<mujoco><worldbody><light pos="0 0 2"/><camera name="c" pos="0 -1 0.5" xyaxes="1 0 0 0 0.5 1"/>
             <geom type="box" size=".1 .1 .1"/></worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    r = mujoco.Renderer(model, 32, 32)
    try:
        r.enable_depth_rendering()
        r.update_scene(data, camera="c")
        depth = r.render()
    finally:
        r.close()
    if not np.isfinite(depth).all() or depth.min() <= 0:
        raise RuntimeError("depth image is not finite and positive")
    return f"MUJOCO_GL={os.environ['MUJOCO_GL']}: depth render ok, box at {depth.min():.2f} m"


def _metaworld():
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    return f"{len(ALL_V3_ENVIRONMENTS)} v3 tasks"


def _ffmpeg():
    import imageio_ffmpeg

    return imageio_ffmpeg.get_ffmpeg_exe()


FIXES = {
    "torch": "pip install torch==2.13.0 (CPU) — never an unpinned torch on a CPU machine",
    "headless rendering": "apt-get install -y libegl1 libgl1-mesa-dri libegl-mesa0 (EGL), or set MUJOCO_GL=osmesa "
                          "after apt-get install -y libosmesa6",
    "metaworld": "pip install metaworld packaging (metaworld imports packaging without declaring it)",
    "fpsample": "pip install fpsample (needs g++ to build its sdist)",
    "video encoding": "pip install imageio-ffmpeg",
}


def run_doctor() -> int:
    # The GL backend is fixed when mujoco is first imported (by any check below), so choose it first and
    # as `collect` does (mamba_policy.sim): otherwise the doctor reports as broken what collect renders fine.
    os.environ.setdefault("MUJOCO_GL", "egl")
    if os.environ["MUJOCO_GL"] in ("egl", "osmesa"):
        os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
    checks = [
        ("python", lambda: f"{sys.version.split()[0]} on {platform.platform()}"),
        ("torch", _torch),
        ("diffusers", _module("diffusers")),
        ("safetensors", _module("safetensors")),
        ("mamba_ssm (optional)", _mamba_ssm),
        ("policy families", _families),
        ("inference backends", _inference_backends),
        ("bf16 arithmetic", _precision),
        ("mujoco", _module("mujoco")),
        ("headless rendering", _render),
        ("metaworld", _metaworld),
        ("fpsample", _module("fpsample")),
        ("zarr", _module("zarr")),
        ("video encoding", _ffmpeg),
        ("3-D viewer (optional)", _viewer),
    ]
    failed = 0
    for name, fn in checks:
        ok, name, detail = _check(name, fn)
        print(f"[{'ok' if ok else 'FAIL'}] {name}: {detail}")
        if not ok:
            failed += 1
            if name in FIXES:
                print(f"       fix: {FIXES[name]}")
    print("all checks passed" if not failed else f"{failed} check(s) failed")
    return 1 if failed else 0


def add_cli(sub) -> None:
    p = sub.add_parser("doctor", help="diagnose the install and headless rendering",
                       description="Check torch, the optional CUDA kernels and inference backends, MuJoCo headless rendering (EGL), "
                       "MetaWorld, fpsample, zarr and video encoding, and print a fix for each failure.")
    p.set_defaults(func=lambda args: run_doctor())
