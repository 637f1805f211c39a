"""Session recording: the layout of a session's rerun record (``layout.py``), the recorder
the programs use (``writer.py``) and its raw log (``rawlog.py``), the conversion of raw logs
to rerun (``convert.py``), merging the parts (``merge.py``), reading a session back
(``reader.py``) and the live viewer (``viewer.py``).

rerun is imported lazily: importing this package costs nothing unless a recording is
converted, read or streamed to a viewer.
"""

from hil_recording.layout import *  # noqa: F401,F403  (entity names, blocks, blueprint)
from hil_recording.merge import convert_session, merge_parts
from hil_recording.writer import (FLUSH_TIMEOUT_S, MERGE_SPARE_BYTES, RX_MEMORY, WRITE_ERRORS,
                                  ControllerRecorder, EventRecorder, PlantRecorder, RecordError,
                                  RecordPathError, RecordWriter, add_arguments,
                                  check_record_path, describe_write_error, destination,
                                  open_recorder, recording_enabled, versions)

__all__ = ["FLUSH_TIMEOUT_S", "MERGE_SPARE_BYTES", "RX_MEMORY", "WRITE_ERRORS", "ControllerRecorder",
           "EventRecorder", "PlantRecorder", "RecordError", "RecordPathError", "RecordWriter",
           "add_arguments", "check_record_path", "convert_session", "describe_write_error",
           "destination", "merge_parts", "open_recorder", "recording_enabled", "versions"]
