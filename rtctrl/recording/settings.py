"""The ``recording`` configuration section (light module: no heavy imports)."""
from __future__ import annotations

import time
from dataclasses import dataclass

from rtctrl.schema import setting
from rtctrl.errors import ConfigError


@dataclass(frozen=True)
class RecordingConfig:
    """MCAP recording of every cycle (one file per run, rotated by size and duration, old files deleted).

    A chunk is closed (compressed, written and flushed to the OS) when it is
    ``chunk_time`` old or ``chunk_size`` big, whichever comes first, so a
    killed writer loses at most ``chunk_time`` of data (plus what the ring in
    front of the recorder held).

    ``folder``: an absolute path (``~`` expanded) is taken as it is; a relative one lies in the
    state directory: ``$STATE_DIRECTORY`` (systemd ``StateDirectory=``), else
    ``$XDG_STATE_HOME/rtctrl``, else ``~/.local/state/rtctrl`` (never the working directory, never the
    config file's folder: a daemon's working directory is ``/`` and configs live in read-only places).
    Rotation, retention: see :mod:`rtctrl.recording.rotation`.
    """

    enabled: bool = setting(True, doc="record every run (`rtctrl run --record FILE` names the file; "
                            "otherwise a timestamped file in `folder`)")
    folder: str = setting("recordings", doc="folder of the timestamped recordings: absolute (~ expanded), or "
                          "relative = inside the state directory $STATE_DIRECTORY (systemd StateDirectory=), else "
                          "$XDG_STATE_HOME/rtctrl, else ~/.local/state/rtctrl; created when missing")
    file_pattern: str = setting("rtctrl-%Y%m%d-%H%M%S.mcap",
                                doc="file name of a timestamped recording: time.strftime pattern of the local "
                                "start time, must end in .mcap (a -1, -2 ... suffix avoids overwriting)")
    chunk_time: float = setting(0.5, unit="s", doc="close the open chunk once it is this old (wall clock of the "
                                "writer) or spans this much loop time: bounds the data lost on a crash",
                                gt=0.0, le=1.0)
    chunk_size: int = setting(1048576, unit="B", doc="close the open chunk once it holds this many uncompressed "
                              "bytes (at most 16 MiB: the reader refuses chunks past 32 MiB as hostile)", ge=1024,
                              le=16 << 20)
    compression: str = setting("zstd", doc="chunk compression", choices=("zstd", "none"))
    rotate_bytes: int = setting(1 << 30, unit="B", doc="start a new file (<stem>_000001.mcap, ...) at the first chunk "
                                "boundary once the file holds this many bytes; each file is complete (footer, "
                                "summary, statistics, metadata); 0 = no rotation by size, else >= 65536", ge=0)
    rotate_seconds: float = setting(3600.0, unit="s", doc="start a new file once the file spans this much loop "
                                    "time; 0 = no rotation by duration, else >= 1", ge=0.0)
    keep_files: int = setting(0, doc="retention: at most this many recordings in folder (oldest deleted first, "
                              "never the file being written), checked whenever a file starts; 0 = no limit", ge=0)
    keep_bytes: int = setting(10 << 30, unit="B", doc="retention: delete the oldest recordings in folder until "
                              "the finished ones total at most this many bytes, whenever a file starts (disk use "
                              "<= keep_bytes + the file being written); 0 = no limit", ge=0)
    scene_rate: float = setting(25.0, unit="Hz", doc="rate of the Foxglove robot scene /rtctrl/scene "
                                "(foxglove.SceneUpdate) and tool frame /rtctrl/tf in the recording; 0 = none",
                                ge=0.0, le=200.0)

    def validate(self) -> None:
        if "/" in self.file_pattern or not self.file_pattern.endswith(".mcap"):
            raise ConfigError("file_pattern", f"must be a file name ending in .mcap, got {self.file_pattern!r}")
        try:
            time.strftime(self.file_pattern)
        except ValueError as exc:
            raise ConfigError("file_pattern", f"not a valid strftime pattern ({exc}): {self.file_pattern!r}") \
                from None
        if not self.folder:
            raise ConfigError("folder", "must not be empty")
        if 0 < self.rotate_bytes < 65536:
            raise ConfigError("rotate_bytes", f"must be 0 (no rotation by size) or >= 65536, got {self.rotate_bytes}")
        if 0 < self.rotate_seconds < 1.0:
            raise ConfigError("rotate_seconds", f"must be 0 (no rotation by duration) or >= 1, "
                              f"got {self.rotate_seconds:g}")
