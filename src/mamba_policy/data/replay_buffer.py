"""The demonstration file: a zarr group with ``data/<array>`` (first axis = steps) and ``meta/episode_ends``.

Reads zarr v3 files written here and zarr v2 files written by DP3 (numcodecs Blosc). The whole buffer is
loaded into numpy once: reading windows from zarr costs about 1 ms per array, from numpy about 1 us.
Writing is atomic: a temporary directory next to the target, renamed into place when complete.
"""

from __future__ import annotations

import os
import shutil
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from ..fileio import recover_leftovers, replace_dir

DATA_GROUP = "data"
EPISODE_ENDS = "meta/episode_ends"
CHUNK_STEPS = 100  # as DP3
RECORDED_FORMAT = "mamba-policy demonstrations v1"  # real/recorder.py's datasets, which grow by appends
FLOAT_ARRAYS = ("point_cloud", "state", "action", "full_state")  # measured quantities, never ints or text


@dataclass
class ReplayBuffer:
    """Arrays of all steps of all episodes, in memory.

    `data` maps names (``point_cloud``, ``state``, ``action``, ``full_state``, ...) to arrays whose first
    axis is the step; episode ``i`` is ``[episode_ends[i-1], episode_ends[i])``.
    """

    data: dict[str, np.ndarray]
    episode_ends: np.ndarray
    attrs: dict[str, Any] = field(default_factory=dict)
    path: str = "<memory>"

    def __post_init__(self) -> None:
        self.episode_ends = np.asarray(self.episode_ends)
        validate(self.data, self.episode_ends, self.path)
        self.episode_ends = self.episode_ends.astype(np.int64)

    # -- reading -------------------------------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | os.PathLike, keys: Sequence[str] | None = None) -> "ReplayBuffer":
        """Open a zarr v2 or v3 directory and load `keys` of ``data/`` (all arrays when None) into numpy."""
        import zarr

        p = Path(path)
        if not p.exists():
            raise FileNotFoundError(f"no dataset at {p}")
        try:
            root = zarr.open_group(str(p), mode="r")
        except Exception as err:  # noqa: BLE001 - zarr raises several types for non-zarr directories
            raise ValueError(f"{p} is not a zarr group: {err}") from err
        if DATA_GROUP not in root:
            raise ValueError(f"{p} has no '{DATA_GROUP}' group (expected data/point_cloud, data/state, ...)")
        data_group = _meta(p, DATA_GROUP, lambda: root[DATA_GROUP])
        available = _meta(p, DATA_GROUP, lambda: sorted(name for name, _ in data_group.arrays()))
        names = available if keys is None else list(keys)
        missing = [k for k in names if k not in available]
        if missing:
            raise ValueError(f"{p} has no array data/{missing[0]} (it has: {', '.join(available) or 'none'})")
        if EPISODE_ENDS not in root:
            raise ValueError(f"{p} has no array {EPISODE_ENDS}")
        ends = _meta(p, EPISODE_ENDS, lambda: root[EPISODE_ENDS])
        episode_ends = _read(p, EPISODE_ENDS, ends)
        # episode_ends is the commit marker of an append (real/recorder.py): steps after its last entry
        # belong to an episode whose write was interrupted, and are not part of the dataset
        appendable = root.attrs.get("format") == RECORDED_FORMAT  # other files: a short episode_ends is an error
        committed = (int(episode_ends[-1]) if appendable and episode_ends.ndim == 1 and episode_ends.size
                     else None)
        arrays = {k: _read(p, f"{DATA_GROUP}/{k}", _meta(p, f"{DATA_GROUP}/{k}", lambda k=k: data_group[k]),
                           committed) for k in names}
        return cls(arrays, episode_ends, attrs=dict(root.attrs), path=str(p))

    # -- views ---------------------------------------------------------------------------------------------
    @property
    def n_steps(self) -> int:
        """Total steps over all episodes."""
        return int(self.episode_ends[-1])

    @property
    def n_episodes(self) -> int:
        """Number of episodes."""
        return int(len(self.episode_ends))

    @property
    def episode_starts(self) -> np.ndarray:
        """First step of each episode."""
        return np.concatenate([[0], self.episode_ends[:-1]]).astype(np.int64)

    @property
    def episode_lengths(self) -> np.ndarray:
        """Steps in each episode."""
        return np.diff(np.concatenate([[0], self.episode_ends])).astype(np.int64)

    def episode_slice(self, i: int) -> slice:
        """Step range of episode `i` (negative counts from the end)."""
        n = self.n_episodes
        if not -n <= i < n:
            raise ValueError(f"{self.path} has {n} episodes; episode {i} does not exist")
        i %= n
        return slice(int(self.episode_starts[i]), int(self.episode_ends[i]))

    def episode(self, i: int) -> dict[str, np.ndarray]:
        """All arrays of episode `i`."""
        s = self.episode_slice(i)
        return {k: v[s] for k, v in self.data.items()}

    # -- writing -------------------------------------------------------------------------------------------
    def save(self, path: str | os.PathLike, *, overwrite: bool = False) -> Path:
        """Write as zarr v3 (Blosc zstd, 100-step chunks), atomically."""
        return write_zarr(path, self.data, self.episode_ends, self.attrs, overwrite=overwrite)


def validate(data: Mapping[str, np.ndarray], episode_ends: np.ndarray, path: str) -> None:
    """Raise ValueError naming the file and array when the buffer is inconsistent."""
    ends = np.asarray(episode_ends)
    if ends.ndim != 1 or ends.size == 0:
        raise ValueError(f"{path}: {EPISODE_ENDS} must be a non-empty 1-D array, got shape {ends.shape}")
    if not np.issubdtype(ends.dtype, np.integer):
        raise ValueError(f"{path}: {EPISODE_ENDS} must hold integers, got dtype {ends.dtype}")
    steps = np.diff(np.concatenate([[0], ends]))
    if np.any(steps <= 0):
        bad = int(np.flatnonzero(steps <= 0)[0])
        raise ValueError(
            f"{path}: {EPISODE_ENDS} must be strictly increasing and positive; "
            f"entry {bad} is {int(ends[bad])} after {int(ends[bad - 1]) if bad else 0}"
        )
    if not data:
        raise ValueError(f"{path}: no arrays under {DATA_GROUP}/")
    n = int(ends[-1])
    for name, arr in data.items():
        if name in FLOAT_ARRAYS and not np.issubdtype(arr.dtype, np.floating):
            raise ValueError(f"{path}: array {DATA_GROUP}/{name} must hold floats, got dtype {arr.dtype}")
        if arr.ndim == 0 or arr.shape[0] != n:
            length = arr.shape[0] if arr.ndim else "a scalar"
            raise ValueError(
                f"{path}: array {DATA_GROUP}/{name} has {length} steps but {EPISODE_ENDS} ends at {n}"
            )
        if np.issubdtype(arr.dtype, np.floating):
            finite = np.isfinite(arr.reshape(n, -1)).all(axis=1)
            if not finite.all():
                step = int(np.flatnonzero(~finite)[0])
                episode = int(np.searchsorted(ends, step, side="right"))
                raise ValueError(
                    f"{path}: array {DATA_GROUP}/{name} has NaN or inf at step {step} (episode {episode})"
                )


def _meta(path: Path, name: str, get: Any) -> Any:
    """``get()``, with a broken zarr.json/.zarray under ``name`` reported as a message naming it."""
    try:
        return get()
    except Exception as err:  # noqa: BLE001 - zarr raises JSON, key and value errors for broken metadata
        text = " ".join(str(err).split())
        raise ValueError(f"{path}: cannot read the metadata of {name}: {type(err).__name__}: {text}") from err


def _read(path: Path, name: str, arr: Any, steps: int | None = None) -> np.ndarray:
    """Read a zarr array (its first ``steps`` steps when it holds more: an interrupted append's tail is
    skipped with a warning), turning codec and chunk errors into a message naming file and array."""
    tail = steps is not None and arr.ndim > 0 and arr.shape[0] > steps
    if tail:
        import warnings

        warnings.warn(f"{path}: ignoring {arr.shape[0] - steps} steps of {name} after the last episode end "
                      f"(an episode whose recording was interrupted)", stacklevel=3)
    check_chunks(path, name, arr, steps if tail else None)
    try:
        return np.asarray(arr[:steps] if tail else arr[...])
    except Exception as err:  # noqa: BLE001 - any decode failure means a corrupt file
        raise ValueError(f"{path}: cannot read array {name}: {type(err).__name__}: {err}") from err


def check_chunks(path: Path, name: str, arr: Any, steps: int | None = None) -> None:
    """Every chunk file present and, where Blosc is the outer codec, exactly as long as its header says.

    zarr reads a missing chunk as the fill value (silent zeros), and Blosc trusts a chunk's header: a
    truncated chunk makes it read past the end of the buffer in zarr's decode threads, which crashes the
    process at random. Both are checked here, before zarr decodes anything.
    """
    meta = arr.metadata
    chunks = tuple(int(c) for c in arr.chunks)
    shape = tuple(int(n) for n in arr.shape)
    if steps is not None and shape:
        shape = (min(shape[0], steps), *shape[1:])  # only the chunks holding the first ``steps`` steps
    grid = tuple(-(-n // c) if c else 0 for n, c in zip(shape, chunks))
    blosc = _outer_blosc(meta)
    expected = int(np.prod(chunks)) * np.dtype(arr.dtype).itemsize if blosc else 0
    root = Path(path) / name
    for coords in np.ndindex(*grid):
        key = meta.encode_chunk_key(coords)
        where = f"{path}: array {name} chunk {key}"
        if len(chunks) and chunks[0]:
            where += f" (steps {coords[0] * chunks[0]}-{min((coords[0] + 1) * chunks[0], arr.shape[0]) - 1})"
        file = root / key
        try:
            size = file.stat().st_size
        except FileNotFoundError:
            raise ValueError(f"{where} is missing: the file is incomplete (zarr would silently read "
                             f"it as fill values)") from None
        if not blosc:
            continue
        with open(file, "rb") as f:
            header = f.read(16)
        if len(header) < 16:
            raise ValueError(f"{where} is truncated: {size} bytes, shorter than a Blosc header")
        nbytes, cbytes = (int.from_bytes(header[i:i + 4], "little") for i in (4, 12))
        if cbytes != size or nbytes != expected:
            raise ValueError(f"{where} is truncated or corrupt: {size} bytes on disk, its header says "
                             f"{cbytes} compressed / {nbytes} raw (expected {expected} raw)")


def _outer_blosc(meta: Any) -> bool:
    """Whether the bytes on disk are one Blosc frame (zarr v3: Blosc last; v2: Blosc compressor)."""
    codecs = getattr(meta, "codecs", None)
    if codecs is not None:
        return bool(codecs) and type(codecs[-1]).__name__ == "BloscCodec"
    return type(getattr(meta, "compressor", None)).__name__ == "Blosc"


def is_dataset(path: str | os.PathLike) -> bool:
    """Whether ``path`` looks like a demonstration file (zarr v2 or v3 with ``data/`` and ``meta/episode_ends``)."""
    p = Path(path)
    if not p.is_dir() or not ((p / "zarr.json").is_file() or (p / ".zgroup").is_file()):
        return False
    return (p / DATA_GROUP).is_dir() and (p / EPISODE_ENDS).is_dir()


def dataset_attrs(path: str | os.PathLike) -> dict[str, Any]:
    """A demonstration file's attributes without reading its arrays; {} when there is none or it cannot be
    read (the dataset loader reports why)."""
    try:
        import zarr

        return dict(zarr.open_group(str(path), mode="r").attrs)
    except Exception:  # noqa: BLE001
        return {}


def check_replaceable(target: Path, overwrite: bool) -> None:
    """An existing ``target`` may be replaced only with ``overwrite`` and only when it is a dataset: the
    directory named by a mistyped ``--out`` (a run, a folder of notes) is never deleted."""
    target = Path(target)
    if not target.exists():
        return
    if not overwrite:
        raise ValueError(f"{target} already exists; pass overwrite=True (--overwrite) to replace it")
    if not is_dataset(target):
        kind = "directory" if target.is_dir() else "file"
        listing = ", ".join(sorted(e.name for e in target.iterdir())[:5]) if target.is_dir() else ""
        raise ValueError(f"--overwrite replaces only a demonstration dataset, and {target} is a {kind} that is "
                         f"not one{f' (it holds {listing})' if listing else ''}; remove it yourself or "
                         f"choose another --out")


def write_zarr(
    path: str | os.PathLike,
    data: Mapping[str, np.ndarray],
    episode_ends: Iterable[int],
    attrs: Mapping[str, Any] | None = None,
    *,
    overwrite: bool = False,
) -> Path:
    """Write a replay buffer as zarr v3, atomically; an existing target is replaced only with `overwrite`.

    The arrays go to a hidden temporary directory next to the target, which is renamed into place only
    after every array is written, so an interrupted run never leaves a half dataset at `path`.
    """
    import zarr
    from zarr.codecs import BloscCodec

    target = Path(path)
    ends = np.asarray(list(episode_ends), dtype=np.int64)
    validate(data, ends, str(target))
    check_replaceable(target, overwrite)
    recover_leftovers(target)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = target.parent / f".{target.name}.tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    try:
        root = zarr.open_group(str(tmp), mode="w", zarr_format=3)
        group = root.create_group(DATA_GROUP)
        codec = BloscCodec(cname="zstd", clevel=3, shuffle="bitshuffle")
        for name, arr in data.items():
            arr = np.ascontiguousarray(arr)
            chunks = (min(CHUNK_STEPS, arr.shape[0]),) + arr.shape[1:]
            # zarr skips chunks that equal the fill value; every chunk is written so that load() can tell a
            # missing (damaged) chunk from an all-zero one
            group.create_array(name, data=arr, chunks=chunks, compressors=codec, config={"write_empty_chunks": True})
        meta = root.create_group("meta")
        meta.create_array("episode_ends", data=ends, chunks=(len(ends),), compressors=codec,
                          config={"write_empty_chunks": True})
        root.attrs.update(_jsonable(dict(attrs or {})))
        replace_dir(tmp, target)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return target


def _jsonable(value: Any) -> Any:
    """numpy scalars and tuples -> plain JSON types, for zarr attributes."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    return value
