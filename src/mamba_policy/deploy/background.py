"""An asyncio websocket server run from a daemon thread, so tests, benchmarks and a simulator can drive it
from ordinary (blocking) code and stop it from any thread."""

from __future__ import annotations

import asyncio
import threading
from typing import Awaitable, Callable


class BackgroundServer:
    """Subclasses implement ``serve(ready)`` as a coroutine that calls :meth:`_serving` once inside its loop,
    calls ``ready(port)`` when it listens and returns once the event it got is set."""

    def __init__(self) -> None:
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread: threading.Thread | None = None

    def _serving(self) -> asyncio.Event:
        """Record the running loop; the returned event is set by :meth:`stop`."""
        self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
        return self._stop

    serve: Callable[[Callable[[int], None]], Awaitable[None]]

    def start_in_thread(self, timeout: float = 10.0, name: str = "server") -> None:
        started = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self.serve(lambda _port: started.set())),
                                        daemon=True, name=name)
        self._thread.start()
        if not started.wait(timeout):
            raise RuntimeError(f"the {name} did not start within {timeout:g} s")

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None:
            self._loop.call_soon_threadsafe(self._stop.set)
        if self._thread is not None:
            self._thread.join(10)
