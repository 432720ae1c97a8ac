"""The timing limits a daemon test lifts where timing is not its subject.

This shared VM stalls for tens of ms at times, beside two CPU hogs for hundreds: a daemon test of
telemetry, recording or the live view must not end in a (correct) safety stop for a stalled loop.
Both stall rules are lifted together: the loop's own (``loop.max_command_age``) and the drives'
(``drives.command_timeout``; a stall past it makes every sim drive quick-stop itself). The rules
themselves are tested deterministically on the simulated clock (test_loop_scheduler.py) and with
real stalls (test_daemon.py, test_emulate_process.py).
"""
LIFTED_TIMING = ("loop.max_command_age=1.0", "drives.command_timeout=2.0", "loop.gate_seconds=0.2",
                 "loop.allow_degraded=true")
