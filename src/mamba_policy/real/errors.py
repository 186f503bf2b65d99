"""The named errors of real data: each bad input gets its own class, so a caller (or a test) can tell a
truncated bag from a wrong encoding without parsing messages. All are ValueErrors, which the CLI prints as
one line."""

from __future__ import annotations


# the errors of camera geometry live below both the simulators and this package
from ..geometry.errors import (  # noqa: F401 - re-exported: one class per error everywhere
    EmptyCropError, IntrinsicsMismatchError, RealDataError, TooFewPointsError, WrongEncodingError,
)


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
