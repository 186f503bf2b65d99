"""The named errors of real data: each bad input gets its own class, so a caller (or a test) can tell a
truncated bag from a wrong encoding without parsing messages. All are ValueErrors, which the CLI prints as
one line."""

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


class MissingTopicError(RealDataError):
    """A topic, column, stream or file the import needs is not in the recording."""


class TruncatedRecordingError(RealDataError):
    """The recording ends or breaks part-way (a cut bag, a short video, a missing frame file)."""


class UnalignedTimestampsError(RealDataError):
    """Streams cannot be matched to the control rate within the allowed time offset."""


__all__ = [
    "EmptyCropError", "IntrinsicsMismatchError", "MissingTopicError", "RealDataError", "TooFewPointsError",
    "TruncatedRecordingError", "UnalignedTimestampsError", "WrongEncodingError",
]
