"""A websocket proxy on loopback that makes the network as bad as asked: latency, jitter, lost,
duplicated, reordered and truncated messages. It forwards whole websocket messages, so each fault hits one
protocol message, the way a real link's loss and reconnects look to the robot."""

from __future__ import annotations

import asyncio
import random
import time
from collections import Counter
from dataclasses import dataclass

from .background import BackgroundServer


@dataclass
class Faults:
    """``rtt_s``: added round trip (half each way) plus up to ``jitter_s`` more per message; the rest are
    probabilities per message."""

    rtt_s: float = 0.0
    jitter_s: float = 0.0
    drop: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    truncate: float = 0.0
    reorder_delay_s: float = 0.05  # a reordered message comes this much later; messages after it overtake it
    seed: int = 0


class FaultProxy(BackgroundServer):
    def __init__(self, upstream: str, faults: Faults | None = None, host: str = "127.0.0.1", port: int = 0) -> None:
        super().__init__()
        self.upstream, self.faults, self.host, self.port = upstream, faults or Faults(), host, port
        self.counts: Counter[str] = Counter()
        self._rng = random.Random(self.faults.seed)

    async def _pump(self, source, sink, direction: str) -> None:
        f = self.faults
        out: asyncio.Queue = asyncio.Queue()
        last_due = 0.0

        async def deliver() -> None:
            while True:
                due, data = await out.get()
                await asyncio.sleep(max(0.0, due - time.monotonic()))
                await sink.send(data)

        async def late(batch: list[bytes], delay: float) -> None:
            await asyncio.sleep(delay)
            for data in batch:
                await sink.send(data)

        sender = asyncio.create_task(deliver())
        stragglers: set[asyncio.Task] = set()
        try:
            async for data in source:
                self.counts[f"{direction}_messages"] += 1
                r = self._rng.random
                if r() < f.drop:
                    self.counts[f"{direction}_dropped"] += 1
                    continue
                if r() < f.truncate and len(data) > 1:
                    data = data[: len(data) // 2]
                    self.counts[f"{direction}_truncated"] += 1
                batch = [data] * (2 if r() < f.duplicate else 1)
                if len(batch) == 2:
                    self.counts[f"{direction}_duplicated"] += 1
                if r() < f.reorder:
                    self.counts[f"{direction}_reordered"] += 1
                    task = asyncio.create_task(late(batch, f.rtt_s / 2 + f.reorder_delay_s))
                    stragglers.add(task)
                    task.add_done_callback(stragglers.discard)
                    continue
                due = max(last_due, time.monotonic() + f.rtt_s / 2 + r() * f.jitter_s)
                last_due = due
                for item in batch:
                    out.put_nowait((due, item))
        finally:
            sender.cancel()
            for task in list(stragglers):
                task.cancel()

    async def _handler(self, client) -> None:
        import inspect

        from websockets.asyncio.client import connect

        self.counts["connections"] += 1
        direct = {"proxy": None} if "proxy" in inspect.signature(connect).parameters else {}
        try:
            async with connect(self.upstream, compression=None, max_size=None, **direct) as server:
                tasks = [asyncio.create_task(self._pump(client, server, "up")),
                         asyncio.create_task(self._pump(server, client, "down"))]
                await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
                for t in tasks:
                    t.cancel()
        except Exception:  # upstream down or gone: the client sees its connection close
            self.counts["upstream_failures"] += 1

    async def serve(self, ready) -> None:
        from websockets.asyncio.server import serve

        stop = self._serving()
        async with serve(self._handler, self.host, self.port, compression=None, max_size=None) as server:
            self.port = server.sockets[0].getsockname()[1]
            ready(self.port)
            await stop.wait()

    def start(self) -> str:
        """Run in a background thread; returns the URL the robot should connect to."""
        self.start_in_thread(name="fault proxy")
        return f"ws://{self.host}:{self.port}"
