"""Demonstration data: clean sets (demos), the raw format (raw), synthetic recordings (synth), cleaning (clean)."""

from .clean import CleaningConfig, CleaningResult, clean_dataset, clean_recordings
from .demos import FORK_POSE_KINDS, FORK_POSE_NAMES, DataError, DemoSet, Normaliser
from .raw import Recording, RawDataError, read_dataset, read_recording
from .synth import synthesize

__all__ = [
    "CleaningConfig", "CleaningResult", "clean_dataset", "clean_recordings",
    "FORK_POSE_KINDS", "FORK_POSE_NAMES", "DataError", "DemoSet", "Normaliser",
    "Recording", "RawDataError", "read_dataset", "read_recording", "synthesize",
]
