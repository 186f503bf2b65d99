"""Read a recording back with rerun's own reader: per entity its rows (static and on a timeline), each a
dict of column name -> value. What the tests check a recording against, and a start for a script that
wants the numbers of a session (the runner's JSONL log is the simpler one for that)."""

from __future__ import annotations

import os
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Any

from . import require_rerun


@dataclass
class Entity:
    """The rows of one entity path: ``static`` (one dict per static write) and ``rows`` (time-indexed ones,
    in the order of ``timeline`` when given to :func:`read_recording`)."""

    path: str
    static: list[dict[str, Any]] = field(default_factory=list)
    rows: list[dict[str, Any]] = field(default_factory=list)

    def column(self, name: str) -> list[Any]:
        """One column over the time-indexed rows (``Points3D:positions``, ``Scalars:scalars``, ``tick``...)."""
        return [r[name] for r in self.rows if name in r]


def read_recording(path: str | os.PathLike, timeline: str = "tick") -> dict[str, Entity]:
    """Every entity of the first recording in ``path`` (``/``-prefixed paths, as rerun writes them), with
    time-indexed rows sorted by ``timeline``."""
    require_rerun()
    import warnings

    from rerun.chunk import RrdReader

    if not os.path.isfile(path):
        raise FileNotFoundError(f"no recording at {path}")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # a recording without its footer was not closed: say so, do not guess
        try:
            store = RrdReader(str(path)).stream().collect()
        except Warning as w:
            raise ValueError(f"{path} is truncated or was never closed: {w}") from None
    out: dict[str, Entity] = defaultdict(lambda: Entity(""))
    for chunk in store.stream():
        batch = chunk.to_record_batch()
        names = [n for n in batch.schema.names if n != "rerun.controls.RowId"]
        entity = out[chunk.entity_path]
        entity.path = chunk.entity_path
        rows = [dict(zip(names, values)) for values in zip(*(_values(batch.column(n)) for n in names))]
        (entity.static if chunk.is_static else entity.rows).extend(rows)
    for entity in out.values():
        entity.rows.sort(key=lambda r: (r.get(timeline) is None, r.get(timeline) or 0))
    return dict(out)


def _values(column: Any) -> list[Any]:
    """A column as Python values; durations (the ``time`` timeline) as float seconds, timestamps
    (``log_time``) as integer nanoseconds, which datetime cannot hold."""
    import pyarrow as pa

    if pa.types.is_duration(column.type):
        return [None if v is None else v / 1e9 for v in column.cast(pa.int64()).to_pylist()]
    if pa.types.is_timestamp(column.type):
        return column.cast(pa.int64()).to_pylist()
    return column.to_pylist()
