"""The errors of camera geometry: each bad input gets its own class, so a caller (or a test) can tell a wrong
encoding from a calibration that does not fit the frames without parsing messages. All are ValueErrors,
which the CLI prints as one line. `mamba_policy.real.errors` adds the errors of recordings and imports on
top of :class:`RealDataError`."""

from __future__ import annotations


class RealDataError(ValueError):
    """Something about a recording or a camera description is wrong; nothing was written."""


class IntrinsicsMismatchError(RealDataError):
    """The intrinsics do not fit the frames (size, principal point outside the image, CameraInfo disagrees)."""


class TooFewPointsError(RealDataError):
    """Fewer points than the cloud needs survived near/far and the crop box (with ``too_few="error"``)."""


class EmptyCropError(TooFewPointsError):
    """No point of a frame lies inside the crop box: the crop or the extrinsics are wrong."""


class WrongEncodingError(RealDataError):
    """A depth frame is not in an encoding we can read as depth (e.g. rgb8 where 16UC1 was expected)."""


__all__ = ["EmptyCropError", "IntrinsicsMismatchError", "RealDataError", "TooFewPointsError", "WrongEncodingError"]
