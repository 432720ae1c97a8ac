"""MCAP recording of every control cycle: writer, schemas, reading, recovery, statistics, plots.

Runs off the real-time path (in the sidecar process or offline). The names
below are imported lazily on first use, so that ``rtctrl.config`` importing
:mod:`rtctrl.recording.settings` stays light (no numpy, mcap, matplotlib).
"""
from __future__ import annotations

from typing import TYPE_CHECKING

from rtctrl.lazy import lazy_exports

if TYPE_CHECKING:  # what mypy and IDEs see: the same names as _EXPORTS (tests/test_layering.py checks)
    from rtctrl.recording.analysis import (
        recording_stats as recording_stats, recording_tracking as recording_tracking,
        tracking_params as tracking_params)
    from rtctrl.recording.codec import (
        cycle_to_json as cycle_to_json, encode_cycle as encode_cycle, records_from_json as records_from_json)
    from rtctrl.recording.host import host_info as host_info
    from rtctrl.recording.plot import plot_recording as plot_recording
    from rtctrl.recording.reader import (
        Recording as Recording, iter_json_messages as iter_json_messages, read_metadata as read_metadata,
        read_recording as read_recording)
    from rtctrl.recording.recover import RecoveryReport as RecoveryReport, recover as recover
    from rtctrl.recording.schemas import (
        CHANNELS as CHANNELS, CYCLE_SCHEMA as CYCLE_SCHEMA, CYCLE_TOPIC as CYCLE_TOPIC, EVENTS_TOPIC as EVENTS_TOPIC,
        STATUS_TOPIC as STATUS_TOPIC)
    from rtctrl.recording.settings import RecordingConfig as RecordingConfig
    from rtctrl.recording.writer import Recorder as Recorder, recording_path as recording_path

#: public name -> submodule that defines it (imported on first access, see rtctrl.lazy)
_EXPORTS = {
    "Recorder": "writer", "recording_path": "writer",
    "cycle_to_json": "codec", "encode_cycle": "codec", "records_from_json": "codec",
    "Recording": "reader", "read_recording": "reader", "read_metadata": "reader",
    "iter_json_messages": "reader",
    "recover": "recover", "RecoveryReport": "recover",
    "recording_stats": "analysis", "recording_tracking": "analysis", "tracking_params": "analysis",
    "plot_recording": "plot",
    "host_info": "host",
    "RecordingConfig": "settings",
    "CHANNELS": "schemas", "CYCLE_SCHEMA": "schemas", "CYCLE_TOPIC": "schemas",
    "EVENTS_TOPIC": "schemas", "STATUS_TOPIC": "schemas",
}
__all__ = sorted(_EXPORTS)

if not TYPE_CHECKING:
    __getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
