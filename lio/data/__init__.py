"""Canonical data: the sequence type, converters, the simulator and learning windows."""

from lio.data.sequence import FORMAT_VERSION, GroundTruth, ImuData, Sequence, read_sequence, validate, write_sequence

__all__ = ["FORMAT_VERSION", "GroundTruth", "ImuData", "Sequence", "read_sequence", "validate", "write_sequence"]
