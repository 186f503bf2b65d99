"""What the machine is: the facts a run's times depend on, saved beside them.

A leaf module (torch and the standard library only): training records these facts in its summary and the
bench reports them, so both import them from here rather than from each other.
"""

from __future__ import annotations

import platform
import time

import torch


def sync(device) -> None:
    """Wait for queued CUDA work, so a timer measures the work and not its launch (a no-op on CPU)."""
    if str(device).startswith("cuda"):
        torch.cuda.synchronize()


def matmul_gflops(n: int = 2048, repeats: int = 5, device: str = "cpu", dtype: torch.dtype = torch.float32) -> float:
    """The ``dtype`` (fp32 unless told) matmul rate of an n×n product on this process's threads: the best
    repeat, a limit."""
    a, b = torch.randn(n, n, device=device).to(dtype), torch.randn(n, n, device=device).to(dtype)
    times = []
    for _ in range(repeats + 1):
        sync(device)
        t0 = time.perf_counter()
        a @ b
        sync(device)
        times.append(time.perf_counter() - t0)
    return 2 * n**3 / min(times[1:]) / 1e9  # the best repeat: a limit, not a typical speed


def cpu_name() -> str:
    """The CPU's model name (/proc/cpuinfo), else what the platform module knows."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine_facts(device="cpu") -> dict:
    """What a run's times depend on, saved beside them: the same CPU name can hide chips of different speed
    (with and without AMX, say), so the fp32 matmul rate on the run's own threads goes with it."""
    device = str(device)
    facts = {"device": torch.cuda.get_device_name() if device.startswith("cuda") else cpu_name(),
             "torch": torch.__version__, "threads": torch.get_num_threads()}
    if not device.startswith("cuda"):
        facts["cpu_capability"] = torch.backends.cpu.get_cpu_capability()
        try:
            with open("/proc/cpuinfo") as f:
                flags = next((line for line in f if line.startswith("flags")), "").split()
            facts["amx"] = "amx_tile" in flags
            facts["avx512_bf16"] = "avx512_bf16" in flags
        except OSError:
            pass
    facts["fp32_matmul_gflops"] = round(matmul_gflops(1024, 5, device), 1)
    return facts
