"""The signals that stop the daemon, and how its helper processes are kept from dying of them.

A terminal that closes (SIGHUP), Ctrl-C, ``kill -- -PGID`` or a service manager's
``KillMode=control-group`` signals every process of the daemon: the daemon, its sidecar and
multiprocessing's resource tracker alike. The daemon
turns every signal of :data:`STOP_SIGNALS` into a clean stop (:mod:`rtctrl.commands.run`); its
helpers must neither die of one (a killed sidecar leaves a recording without its footer and its
last cycles) nor stop before the daemon has pushed its last cycle. So they are started with these
signals blocked (:func:`stop_signals_blocked`: the mask is inherited through fork and exec): the
sidecar unblocks them once its own handlers are in (:mod:`rtctrl.telemetry.sidecar`), the resource
tracker only SIGINT and SIGTERM, which it ignores (it leaves when the daemon's end of its pipe closes). Stdlib only (a
ground-floor module).
"""
from __future__ import annotations

import signal
from collections.abc import Iterator
from contextlib import contextmanager

#: every signal whose default action ends the process (signal(7)), except the program faults (SEGV,
#: BUS, FPE, ILL, SYS, TRAP, ABRT: a handler cannot resume those) and SIGPIPE / SIGXFSZ (Python
#: ignores them)
STOP_SIGNALS: tuple[int, ...] = tuple(sorted(
    {getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP", "SIGQUIT", "SIGUSR1", "SIGUSR2", "SIGALRM",
                                         "SIGVTALRM", "SIGPROF", "SIGIO", "SIGPWR", "SIGXCPU", "SIGSTKFLT")
     if hasattr(signal, name)}
    | set(range(signal.SIGRTMIN, signal.SIGRTMAX + 1))))


def signal_name(signum: int) -> str:
    """'SIGTERM', ..., 'SIGRTMIN+3' (a real-time signal has no name of its own)."""
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"SIGRTMIN+{signum - signal.SIGRTMIN}"


@contextmanager
def stop_signals_blocked() -> Iterator[None]:
    """Block :data:`STOP_SIGNALS` in the calling thread for the block (a process started in it
    inherits the mask); one that arrives meanwhile stays pending and is delivered at the end."""
    previous = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous)
