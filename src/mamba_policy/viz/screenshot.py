"""A picture of a served viewer: headless Chromium (Debian's ``chromium``) opens the page, and a screenshot is
taken over the DevTools protocol once the page shows what ``ready`` looks for (rerun's web viewer loads its
WebAssembly and draws with a software rasteriser, which takes seconds). The pictures in docs/viewer.md and
the web viewer's test are taken this way.

    python -m mamba_policy.viz.screenshot URL out.png [--seconds 60]
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import json
import shutil
import subprocess
import tempfile
import time
import urllib.request
from pathlib import Path
from typing import Callable

import numpy as np

BROWSERS = ("chromium", "chromium-browser", "google-chrome")
FLAGS = ("--headless=new", "--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader",
         "--hide-scrollbars", "--mute-audio", "--no-first-run", "--remote-debugging-port=0")


def find_browser() -> str | None:
    """The path of a Chromium on PATH, or None."""
    for name in BROWSERS:
        path = shutil.which(name)
        if path:
            return path
    return None


def screenshot(url: str, out: str | Path, *, width: int = 1280, height: int = 720, seconds: float = 90.0,
               ready: Callable[[np.ndarray], bool] | None = None, settle: float = 3.0) -> np.ndarray:
    """Open ``url``, wait until ``ready(pixels)`` holds for a screenshot (H, W, 3 uint8) or ``seconds`` pass,
    and write the last screenshot to ``out`` (PNG); returns its pixels. Without ``ready``: the first picture
    that is no longer the loading screen (more than a few colours), ``settle`` seconds later."""
    browser = find_browser()
    if browser is None:
        raise FileNotFoundError("no Chromium found (apt-get install chromium)")
    with tempfile.TemporaryDirectory(prefix="mamba-shot-") as profile:
        proc = subprocess.Popen([browser, *FLAGS, f"--user-data-dir={profile}", f"--window-size={width},{height}",
                                 "about:blank"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            port = _devtools_port(Path(profile), proc, deadline=time.monotonic() + 30)
            png = asyncio.run(_capture(port, url, width, height, seconds, ready or _drawn, settle))
        finally:
            proc.terminate()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    target = Path(out)
    target.parent.mkdir(parents=True, exist_ok=True)
    target.write_bytes(png)
    return _pixels(png)


def _devtools_port(profile: Path, proc: subprocess.Popen, deadline: float) -> int:
    """Chromium writes the port it chose into its profile's DevToolsActivePort."""
    f = profile / "DevToolsActivePort"
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"chromium exited with code {proc.returncode} before it opened DevTools")
        if f.is_file():
            text = f.read_text().split()
            if text:
                return int(text[0])
        time.sleep(0.1)
    raise TimeoutError("chromium did not open its DevTools port within 30 s")


async def _capture(port: int, url: str, width: int, height: int, seconds: float,
                   ready: Callable[[np.ndarray], bool], settle: float) -> bytes:
    import websockets

    with urllib.request.urlopen(f"http://127.0.0.1:{port}/json", timeout=10) as r:
        pages = [t for t in json.load(r) if t.get("type") == "page"]
    async with websockets.connect(pages[0]["webSocketDebuggerUrl"], max_size=64 * 2**20) as ws:
        ids = iter(range(1, 1 << 30))

        async def call(method: str, **params) -> dict:
            n = next(ids)
            await ws.send(json.dumps({"id": n, "method": method, "params": params}))
            while True:
                msg = json.loads(await asyncio.wait_for(ws.recv(), timeout=30))
                if msg.get("id") == n:
                    return msg.get("result", {})

        await call("Emulation.setDeviceMetricsOverride", width=width, height=height, deviceScaleFactor=1, mobile=False)
        await call("Page.navigate", url=url)
        async def shot() -> bytes | None:  # None while the page cannot be captured yet (still navigating)
            data = (await call("Page.captureScreenshot", format="png")).get("data")
            return base64.b64decode(data) if data else None

        deadline = time.monotonic() + seconds
        png = None
        while time.monotonic() < deadline:
            await asyncio.sleep(1.0)
            png = await shot() or png
            if png is not None and ready(_pixels(png)):
                await asyncio.sleep(settle)  # let the last frames of data arrive and draw
                return await shot() or png
        if png is None:
            raise TimeoutError(f"chromium could not take a picture of {url} within {seconds:.0f} s")
        return png


def _pixels(png: bytes) -> np.ndarray:
    import io

    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


def _drawn(pixels: np.ndarray) -> bool:
    """Past the loading screen: the viewer's panels make many distinct colours, the logo only a few."""
    sample = pixels[::8, ::8].reshape(-1, 3)
    return len(np.unique(sample // 16, axis=0)) > 40


def colour_pixels(pixels: np.ndarray, colour: tuple[int, int, int], tolerance: int = 40) -> int:
    """How many pixels are within ``tolerance`` of ``colour`` in every channel."""
    diff = np.abs(pixels.astype(np.int32) - np.asarray(colour, np.int32))
    return int(np.all(diff <= tolerance, axis=-1).sum())


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("url")
    p.add_argument("out")
    p.add_argument("--seconds", type=float, default=90.0)
    p.add_argument("--width", type=int, default=1280)
    p.add_argument("--height", type=int, default=720)
    a = p.parse_args()
    screenshot(a.url, a.out, width=a.width, height=a.height, seconds=a.seconds)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
