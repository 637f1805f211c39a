"""Session recording: the layout of a session's rerun record (``layout.py``), the writer the
programs use (``writer.py``), merging the parts (``merge.py``), reading a session back
(``reader.py``) and the live viewer (``viewer.py``).

rerun is imported lazily: importing this package costs nothing unless a recording is opened.
"""

from hil_recording.layout import *  # noqa: F401,F403  (entity names, blocks, blueprint)
from hil_recording.merge import merge_parts
from hil_recording.writer import (FLUSH_TIMEOUT_S, MERGE_SPARE_BYTES, RX_MEMORY, WRITE_ERRORS,
                                  ControllerRecorder, EventRecorder, PlantRecorder, RecordError,
                                  RecordPathError, RecordWriter, add_arguments,
                                  check_record_path, describe_write_error, destination,
                                  open_recorder, recording_enabled, versions)

__all__ = ["FLUSH_TIMEOUT_S", "MERGE_SPARE_BYTES", "RX_MEMORY", "WRITE_ERRORS", "ControllerRecorder",
           "EventRecorder", "PlantRecorder", "RecordError", "RecordPathError", "RecordWriter",
           "add_arguments", "check_record_path", "describe_write_error", "destination",
           "merge_parts", "open_recorder", "recording_enabled", "versions"]
