"""The one exception tree of rtctrl.

Every error the package raises on purpose derives from :class:`RtctrlError`,
so a caller (the CLI, the daemon) can catch the whole family in one place and
print one clear line.
"""
from __future__ import annotations


class RtctrlError(Exception):
    """Base of every error rtctrl raises on purpose."""


class ConfigError(RtctrlError, ValueError):
    """A configuration value is unknown, of the wrong type or out of range.

    ``key`` is the dotted path of the offending key (``robot.l1``), ``reason``
    says what is wrong with it; ``str(err)`` is ``"robot.l1: must be > 0, got -0.25"``.
    """

    def __init__(self, key: str, reason: str) -> None:
        self.key = key
        self.reason = reason
        super().__init__(f"{key}: {reason}" if key else reason)

    def under(self, prefix: str) -> "ConfigError":
        """The same error with ``prefix`` prepended to its key path."""
        key = f"{prefix}.{self.key}" if self.key else prefix
        return ConfigError(key, self.reason)


class ModelError(RtctrlError):
    """The robot model cannot evaluate the requested quantity."""


class UnreachablePoseError(ModelError):
    """A tool position is outside the reach of one leg."""


class SingularPoseError(ModelError):
    """A leg is stretched or folded (serial singularity)."""


class DesignError(RtctrlError):
    """An offline synthesis failed or is not accurate enough to be used."""

    def __init__(self, message: str, status: str = "") -> None:
        self.status = status
        super().__init__(message)


class ControlError(RtctrlError):
    """An online control law cannot produce a command."""


class TimingError(RtctrlError):
    """The platform cannot hold the configured period (the start-up gate refused to enable)."""


class DriveError(RtctrlError):
    """A drive or the drive bus misbehaved."""


class DriveStateError(DriveError):
    """A request is not allowed in the drives' current lifecycle state."""


class DriveFaultError(DriveError):
    """A drive reported a fault (EMCY, fault state)."""


class BusConfigError(DriveError):
    """The bus cannot carry the configured traffic (frames per cycle vs bitrate)."""


class DriveTimeoutError(DriveError, TimeoutError):
    """A drive did not answer in time (SDO, heartbeat, TPDO); also a builtin :class:`TimeoutError`."""


class RecordingError(RtctrlError):
    """A recording cannot be written, read or recovered."""


class TelemetryError(RtctrlError):
    """The telemetry / recording sidecar or its zenoh session failed."""


class CommandError(RtctrlError, ValueError):
    """A command-plane request failed validation; ``str()`` is the reply text."""


class OutputError(RtctrlError):
    """An output file or folder of a command cannot be written (one line: the path and why)."""
