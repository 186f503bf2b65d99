"""The image payloads a ROS 2 camera driver publishes, decoded without ROS or OpenCV.

* ``sensor_msgs/Image`` depth (16UC1 / mono16 / 32FC1) and colour (rgb8, bgr8, rgba8, bgra8, mono8);
* ``sensor_msgs/CompressedImage`` from ``compressed_depth_image_transport`` (what realsense-ros publishes on
  ``.../compressedDepth``): ``format`` is ``"<encoding>; compressedDepth [png|rvl]"`` and ``data`` is a 12-byte
  header (int32 format, two float32 depth-quantisation parameters A and B, little-endian) followed by a
  16-bit PNG or by RVL (uint32 width, uint32 height, then the RVL words). 16UC1 keeps the sensor's units;
  32FC1 stores the inverse depth q, so metres are ``A / (q - B)`` and q = 0 is a hole;
* ``sensor_msgs/CompressedImage`` from ``compressed_image_transport`` (``"bgr8; jpeg compressed bgr8"``,
  ``"rgb8; png compressed"``, or a bare ``"jpeg"`` / ``"png"``): colour; a 16-bit PNG there is depth too.

RVL (Wilson, "Fast lossless depth image compression", 2017) is written by hand here because no Python
library reads it: nibble-coded run lengths of zeros and non-zeros, and zigzag deltas of the non-zeros.
"""

from __future__ import annotations

import io
import struct
from typing import Any

import numpy as np

from .errors import TruncatedRecordingError, WrongEncodingError

DEPTH_HEADER = struct.Struct("<iff")  # compressed_depth_image_transport's ConfigHeader (12 bytes)
_SHIFTS = np.arange(28, -1, -4, dtype=np.uint32)  # an RVL word's 8 nibbles, most significant first
_MAX_NIBBLES = 11  # 33 bits: more continuation nibbles than any run or delta of a uint16 image needs


def rvl_decode(payload: bytes | np.ndarray, num_pixels: int, where: str = "RVL data") -> np.ndarray:
    """RVL words -> ``num_pixels`` uint16 values (row-major), as image_transport's ``DecompressRVL``."""
    buf = np.frombuffer(bytes(payload), dtype=np.uint8)
    if buf.size % 4:
        buf = np.concatenate([buf, np.zeros(4 - buf.size % 4, np.uint8)])  # a last partial word is zeros
    words = buf.view("<u4")
    nib = ((words[:, None] >> _SHIFTS[None, :]) & 0xF).astype(np.uint8).reshape(-1)
    ends = np.flatnonzero(nib < 8)  # the last nibble of every value (its continuation bit clear)
    if len(ends) == 0:
        raise TruncatedRecordingError(f"{where}: no complete RVL value")
    starts = np.concatenate([[0], ends[:-1] + 1])
    lengths = ends - starts + 1
    if lengths.max() > _MAX_NIBBLES:
        raise TruncatedRecordingError(f"{where}: an RVL value runs over {lengths.max()} nibbles: corrupt data")
    pos = np.arange(ends[-1] + 1) - np.repeat(starts, lengths)  # each nibble's place within its value
    values = np.add.reduceat((nib[: ends[-1] + 1] & 7).astype(np.int64) << (3 * pos), starts)
    # The run structure (zeros, non-zeros, then that many deltas) is sequential: walk it run by run and
    # gather the deltas' positions, then place them all at once.
    run_pix, run_val, run_len = [], [], []
    i = p = 0
    n_values = len(values)
    while p < num_pixels:
        if i + 1 >= n_values:
            raise TruncatedRecordingError(f"{where}: the RVL data ends after {p} of {num_pixels} pixels")
        zeros, nonzeros = int(values[i]), int(values[i + 1])
        i += 2
        p += zeros
        if p + nonzeros > num_pixels or i + nonzeros > n_values:
            raise TruncatedRecordingError(f"{where}: an RVL run passes the end of the image or the data")
        if nonzeros:
            run_pix.append(p)
            run_val.append(i)
            run_len.append(nonzeros)
        i += nonzeros
        p += nonzeros
    out = np.zeros(num_pixels, dtype=np.uint16)
    if run_len:
        lens = np.asarray(run_len)
        offset = np.arange(int(lens.sum())) - np.repeat(np.cumsum(lens) - lens, lens)
        pix = np.repeat(np.asarray(run_pix), lens) + offset
        v = values[np.repeat(np.asarray(run_val), lens) + offset]
        delta = (v >> 1) ^ -(v & 1)  # zigzag
        out[pix] = (np.cumsum(delta) & 0xFFFF).astype(np.uint16)
    return out


def _png(data: bytes, where: str) -> np.ndarray:
    from PIL import Image

    try:
        with Image.open(io.BytesIO(data)) as img:
            return np.asarray(img)
    except Exception as err:  # noqa: BLE001 - PIL raises several types for a broken image
        raise TruncatedRecordingError(f"{where}: cannot decode the image ({type(err).__name__}: {err})") from err


def _to_units(metres: np.ndarray, depth_scale: float) -> np.ndarray:
    m = np.nan_to_num(np.asarray(metres, dtype=np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    return np.clip(np.rint(m / depth_scale), 0, 65535).astype(np.uint16)


def split_format(fmt: str) -> tuple[str, str]:
    """``"16UC1; compressedDepth rvl"`` -> ("16UC1", "compressedDepth rvl"); a bare ``"png"`` -> ("", "png")."""
    head, sep, tail = str(fmt).partition(";")
    return (head.strip(), tail.strip()) if sep else ("", head.strip())


def decode_compressed_depth(data: bytes, fmt: str, depth_scale: float, where: str) -> np.ndarray:
    """A compressedDepth payload -> uint16 depth in units of `depth_scale` (16UC1 keeps its own units)."""
    encoding, method = split_format(fmt)
    words = method.split()
    codec = words[1].lower() if len(words) > 1 else "png"
    if codec not in ("png", "rvl"):
        raise WrongEncodingError(f"{where}: compressedDepth format {fmt!r}; known: png, rvl")
    enc = encoding.upper()
    if enc not in ("16UC1", "MONO16", "32FC1"):
        raise WrongEncodingError(f"{where}: compressedDepth of {encoding!r}; expected 16UC1 or 32FC1")
    data = bytes(data)
    if len(data) <= DEPTH_HEADER.size:
        raise TruncatedRecordingError(f"{where}: {len(data)} bytes, not even the 12-byte compressedDepth header")
    _, quant_a, quant_b = DEPTH_HEADER.unpack_from(data)
    body = data[DEPTH_HEADER.size:]
    if codec == "png":
        img = _png(body, where)
        if img.dtype != np.uint16 or img.ndim != 2:
            raise WrongEncodingError(f"{where}: the compressedDepth PNG is {img.dtype} {img.shape}; 16-bit grey expected")
    else:
        if len(body) < 8:
            raise TruncatedRecordingError(f"{where}: RVL data without its width and height")
        width, height = struct.unpack_from("<II", body)
        if width == 0 or height == 0 or width * height > 5 * len(body) + 64:  # RVL packs at most ~4 pixels a byte
            raise TruncatedRecordingError(f"{where}: RVL data claims a {width}x{height} image in {len(body)} bytes")
        img = rvl_decode(body[8:], width * height, where).reshape(height, width)
    if enc == "32FC1":  # quantised inverse depth, as the publisher's float32 arithmetic
        q = img.astype(np.float32)
        with np.errstate(divide="ignore", invalid="ignore"):
            metres = np.where(img > 0, np.float32(quant_a) / (q - np.float32(quant_b)), np.float32(np.nan))
        return _to_units(metres, depth_scale)
    return img.astype(np.uint16, copy=False)


def decode_depth_message(msg: Any, msgtype: str, depth_scale: float, where: str) -> np.ndarray:
    """A depth Image or CompressedImage -> (H, W) uint16 in units of `depth_scale`."""
    if msgtype.endswith("CompressedImage"):
        encoding, method = split_format(msg.format)
        if "compresseddepth" in method.lower():
            return decode_compressed_depth(msg.data, msg.format, depth_scale, where)
        kind = method.split()[0].lower() if method else ""
        if kind in ("jpeg", "jpg"):
            raise WrongEncodingError(f"{where}: format {msg.format!r} is JPEG (8-bit, lossy): not depth; "
                                     f"record the depth through compressedDepth or as a raw 16UC1 Image")
        if kind == "png":
            img = _png(bytes(msg.data), where)
            if img.dtype != np.uint16 or img.ndim != 2:
                raise WrongEncodingError(f"{where}: the PNG is {img.dtype} {img.shape}; depth needs 16-bit grey")
            return img
        raise WrongEncodingError(f"{where}: CompressedImage format {msg.format!r}; known for depth: "
                                 f"'16UC1; compressedDepth png', '16UC1; compressedDepth rvl', "
                                 f"'32FC1; compressedDepth', a 16-bit 'png'")
    return decode_raw_depth(msg, depth_scale, where)


def _raw_pixels(msg: Any, channels: int, dtype: np.dtype, where: str) -> np.ndarray:
    raw = np.frombuffer(bytes(msg.data) if not isinstance(msg.data, np.ndarray) else msg.data.tobytes(), np.uint8)
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    row = w * channels * dtype.itemsize
    if raw.size < h * step or step < row:
        raise TruncatedRecordingError(f"{where}: image data holds {raw.size} bytes, {h}x{step} expected")
    img = raw[: h * step].reshape(h, step)[:, :row].copy().view(dtype)
    return img.reshape(h, w, channels) if channels > 1 else img.reshape(h, w)


def decode_raw_depth(msg: Any, depth_scale: float, where: str) -> np.ndarray:
    enc = str(msg.encoding).upper()
    big = bool(msg.is_bigendian)
    if enc in ("16UC1", "MONO16"):
        return _raw_pixels(msg, 1, np.dtype(">u2" if big else "<u2"), where).astype(np.uint16)
    if enc == "32FC1":
        return _to_units(_raw_pixels(msg, 1, np.dtype(">f4" if big else "<f4"), where), depth_scale)
    raise WrongEncodingError(f"{where}: depth encoding {msg.encoding!r}; expected 16UC1 or 32FC1")


def decode_colour_message(msg: Any, msgtype: str, where: str) -> np.ndarray:
    """A colour Image or CompressedImage (JPEG/PNG) -> (H, W, 3) uint8 RGB."""
    if msgtype.endswith("CompressedImage"):
        _, method = split_format(msg.format)
        kind = method.split()[0].lower() if method else ""
        if kind not in ("jpeg", "jpg", "png"):
            raise WrongEncodingError(f"{where}: colour CompressedImage format {msg.format!r}; known: jpeg, png")
        from PIL import Image

        try:
            with Image.open(io.BytesIO(bytes(msg.data))) as img:
                if img.mode not in ("RGB", "RGBA", "L", "P"):
                    raise WrongEncodingError(f"{where}: a {img.mode} image is not colour")
                return np.asarray(img.convert("RGB"))
        except WrongEncodingError:
            raise
        except Exception as err:  # noqa: BLE001 - PIL raises several types for a broken image
            raise TruncatedRecordingError(f"{where}: cannot decode the image ({type(err).__name__}: {err})") from err
    enc = str(msg.encoding).lower()
    layouts = {"rgb8": (3, [0, 1, 2]), "bgr8": (3, [2, 1, 0]), "rgba8": (4, [0, 1, 2]), "bgra8": (4, [2, 1, 0]),
               "mono8": (1, [0, 0, 0])}
    if enc not in layouts:
        raise WrongEncodingError(f"{where}: colour encoding {msg.encoding!r}; known: {', '.join(layouts)}")
    channels, order = layouts[enc]
    img = _raw_pixels(msg, channels, np.dtype(np.uint8), where)
    img = img[..., None] if channels == 1 else img
    return np.ascontiguousarray(img[..., order])


__all__ = ["decode_colour_message", "decode_compressed_depth", "decode_depth_message", "decode_raw_depth",
           "rvl_decode", "split_format"]
