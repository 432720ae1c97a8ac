"""The command plane's vocabulary: its verbs and when each is allowed (ground floor).

The sidecar validates a command's key and payload (:mod:`rtctrl.telemetry.commands`);
the loop decides whether the verb may run now (:func:`refusal`) and carries it out.
Both import these rules from here, so neither reaches into the other's layer.
"""
from __future__ import annotations

#: Every command verb of the command plane (key ``rtctrl/<name>/cmd/<verb>``).
VERBS = ("enable", "disable", "stop", "start_trajectory", "fault_reset")

#: m, largest distance of the measured tool position (FK of the drive angles) from the
#: trajectory's start at which ``start_trajectory`` is accepted: the reference restarts there
#: at rest, so this is the largest step the controller sees.
START_TOLERANCE = 0.005

#: verb -> drive-set states (``drivers.base.DriveState`` names) it is allowed in; None = any.
STATE_RULES: dict[str, tuple[str, ...] | None] = {
    "enable": ("INACTIVE",),
    "disable": ("ACTIVE",),
    "start_trajectory": ("ACTIVE",),
    "fault_reset": ("FAULT",),
    "stop": None,
}


def refusal(verb: str, state: str, trajectory_running: bool, tripped: bool = False) -> str | None:
    """Why ``verb`` is not allowed now (one line), or None when it is.

    ``state`` is the drive set's state name (``drives.state.name``, e.g.
    ``"ACTIVE"``), ``trajectory_running`` whether the reference is playing,
    ``tripped`` whether a safety trip waits for ``fault_reset`` (the drives
    may then be INACTIVE: a quick stop without a drive fault). The loop adds
    the start-position check of ``start_trajectory``. RT-safe (no allocation
    on the allowed path).
    """
    if verb == "fault_reset" and tripped:
        return None
    allowed = STATE_RULES.get(verb, ())
    if allowed is not None and state not in allowed:
        return f"{verb} not allowed in drive state {state} (needs {' or '.join(allowed) or 'nothing'})"
    if verb == "enable" and tripped:
        return "enable refused: a safety stop is pending (send fault_reset first)"
    if verb == "start_trajectory" and trajectory_running:
        return "start_trajectory refused: the trajectory is already running"
    return None
