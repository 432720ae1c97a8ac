"""One measurement of the before/after benchmarks, on the source tree on PYTHONPATH.

Not a benchmark by itself: ``benchmarks/baseline.py`` runs it in a fresh interpreter
per tree and round (``PYTHONPATH=<tree>``, BLAS pinned to one thread) and compares.
It adapts to either API by feature detection (:class:`Api`) -- the only place where
the names of the pre-refactor API (revision 9b788fb) may appear:

* before issue 9: ``drivers.open_drives(cfg)``, ``rtctrl.control.factory.build_controller(cfg,
  design)``, ``rtctrl.aniso.robot_design.load_or_design(cfg)``,
  ``rtctrl.loop.runner.run(cfg, ..., duration=)``, ``rtctrl.loop.record``;
* after: ``rtctrl.assembly`` (``Assembly``, ``build_controller``, ``load_design``), ``rtctrl.record``.

    PYTHONPATH=<tree> python benchmarks/probe.py loop    --out F.npz [--seconds 5] [--cycles 5000]
    PYTHONPATH=<tree> python benchmarks/probe.py control --out F.npz [--kinds ...] [--cycles 3500]
    PYTHONPATH=<tree> python benchmarks/probe.py loop|control --serve ...   # steps on request (baseline.py)

With ``--serve`` the probe builds everything once (imports, design, controller) and then
runs measurement steps as the parent asks (:func:`serve`): the parent keeps one probe per
tree alive and alternates short steps between them, so both trees see the same machine.
``--set key=value`` overrides the configuration (both trees); ``--root DIR`` makes the
probe check that every loaded module of ``rtctrl``, ``drivers`` and ``sim_hw`` comes from
DIR. Results go to ``.npz`` files (arrays, plus a JSON ``meta`` string).
"""
from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import os
import sys
import time
from collections import deque
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

#: An editable install of the project (pip install -e) adds a meta-path finder that maps
#: ``rtctrl`` / ``drivers`` / ``sim_hw`` to ITS checkout and resolves submodules the tree on
#: PYTHONPATH lacks (e.g. ``rtctrl.assembly`` in the baseline) from there: drop it, so every
#: module comes from the tree under test (checked by ``--root``).
sys.meta_path[:] = [f for f in sys.meta_path if not str(getattr(f, "__module__", "")).startswith("__editable__")]

BLOCK = 25          # control: cycles per kind before switching to the next kind (as bench_control)


class Api:
    """The few entry points the probes need, on whichever API the tree on PYTHONPATH has."""

    def __init__(self) -> None:
        from rtctrl import config

        self.config = config
        self.new = importlib.util.find_spec("rtctrl.assembly") is not None
        if self.new:
            from rtctrl import assembly
            from rtctrl.record import new_records

            self.assembly = assembly
        else:
            from rtctrl.loop.record import new_records  # 9b788fb
        self.new_records = new_records
        self.name = "rtctrl.assembly" if self.new else "pre-assembly (9b788fb)"

    def load_design(self, cfg, progress):
        if self.new:
            return self.assembly.load_design(cfg, progress)
        from rtctrl.aniso.robot_design import load_or_design  # 9b788fb
        return load_or_design(cfg, progress)

    def build_controller(self, cfg, design):
        if self.new:
            return self.assembly.build_controller(cfg, design)
        from rtctrl.control.factory import build_controller  # 9b788fb
        return build_controller(cfg, design)

    def drives(self, cfg):
        """UNCONFIGURED sim-backend drive set for a run of ``cfg.loop.duration``."""
        if self.new:
            return self.assembly.Assembly(cfg).drives()
        from drivers import open_drives  # 9b788fb
        return open_drives(cfg)

    def run(self, cfg, *, clock, drives, controller, sinks):
        """The loop for ``cfg.loop.duration`` s."""
        if self.new:
            return self.assembly.Assembly(cfg).run(clock=clock, drives=drives, controller=controller, sinks=sinks)
        from rtctrl.loop.runner import run  # 9b788fb
        return run(cfg, clock=clock, drives=drives, controller=controller, sinks=sinks)


# ----------------------------------------------------------------------------- stand-ins
class NullController:
    """Zero-cost controller: returns zero torque and stamps perf_counter_ns and thread_time_ns
    at every update, so consecutive stamps are the wall / CPU time of one whole loop cycle.
    reset() (called after the runner's warm-up) restarts the stamps."""

    kind = "null"

    def __init__(self, n: int) -> None:
        self.u = np.zeros(4)
        self.wall = np.zeros(n, dtype=np.int64)
        self.cpu = np.zeros(n, dtype=np.int64)
        self.n = n
        self.i = 0
        self._wall, self._cpu = time.perf_counter_ns, time.thread_time_ns

    def reset(self, theta0, t0) -> None:
        self.i = 0

    def elapse(self, periods: int) -> None:
        """No state to carry (the loop's time-true skip, after the refactor)."""

    def update(self, k, fb, rec):
        i = self.i
        if i < self.n:
            self.wall[i] = self._wall()
            self.cpu[i] = self._cpu()
            self.i = i + 1
        return self.u


class NullDrives:
    """Zero-cost drive set (duck-typed, no project code): what is left is the runner's own cost."""

    def __init__(self) -> None:
        from drivers.base import DriveState, Feedback

        self._S = DriveState
        self.state = DriveState.UNCONFIGURED
        self.events: deque = deque(maxlen=256)
        self.fb = Feedback(4)

    def configure(self) -> None:
        self.state = self._S.INACTIVE

    def activate(self) -> None:
        self.state = self._S.ACTIVE

    def deactivate(self) -> None:
        self.state = self._S.INACTIVE

    def quick_stop(self) -> None:
        self.state = self._S.INACTIVE

    def fault_reset(self) -> None:
        self.state = self._S.INACTIVE

    def shutdown(self) -> None:
        self.state = self._S.SHUTDOWN

    def read(self):
        return self.fb

    def write(self, u) -> None:
        pass

    def elapse(self, periods: int) -> None:
        pass


# ----------------------------------------------------------------------------- sessions
def _cfg(api: Api, args, duration: float, extra: tuple[str, ...] = ()):
    """The configuration of a probe run of ``duration`` s: sim backend, overrun skip, no stop on timing
    (the miss rule before the refactor; the command-age rule, the start-up gate and the anytime
    fallback after it)."""
    lifted = (["loop.max_command_age=1.0", "loop.gate_seconds=0", "controller.anytime=false"] if api.new
              else ["loop.max_consecutive_misses=1000000000"])
    return api.config.load(args.config, ["drives.backend=sim", "drives.emulate=none", "loop.overrun=skip",
                                         *lifted, f"loop.duration={duration:.6f}", *args.set, *extra])


class LoopSession:
    """The loop's measurements, one step at a time:

    * ``null N`` / ``sim N``: N cycles on the SimulatedClock with the zero-cost controller, on the
      zero-cost drives (the runner alone) or on the sim backend (runner + drive layer + plant):
      wall and thread-CPU time per cycle (``cycle_<drives>_us``, ``cycle_<drives>_cpu_us``);
    * ``real S``: S seconds on the real clock at loop.period, sim backend, the configured controller
      (built once; computed torque when its design fails, as bench_loop): the records' lateness,
      durations, misses (``real_*``).
    """

    def __init__(self, api: Api, args) -> None:
        from rtctrl.errors import DesignError

        self.api, self.args = api, args
        self.meta: dict = {"design": []}
        cfg = _cfg(api, args, 1.0)
        self.period = cfg.loop.period
        try:
            needs = cfg.controller.kind != "computed_torque"
            design = api.load_design(cfg, self.meta["design"].append) if needs else None
            self.controller = api.build_controller(cfg, design)
            self.overrides: tuple[str, ...] = ()
        except DesignError as exc:
            self.meta["design"].append(f"{cfg.controller.kind} unavailable ({str(exc).splitlines()[0]}); "
                                       "using computed_torque")
            self.overrides = ("controller.kind=computed_torque",)
            self.controller = api.build_controller(self._cfg(1.0), None)
        self.meta.update(controller=self.controller.kind, period=self.period, spin=cfg.loop.spin, reasons=[])

    def _cfg(self, duration: float):
        return _cfg(self.api, self.args, duration, self.overrides)

    def step(self, op: str, amount: float) -> dict:
        from rtctrl.loop.clock import MonotonicClock, SimulatedClock
        from rtctrl.loop.sinks import ArraySink

        api = self.api
        if op in ("null", "sim"):
            n = int(amount)
            cfg = self._cfg(n * self.period)
            ctl = NullController(n + 16)
            drives = NullDrives() if op == "null" else api.drives(cfg)
            try:
                res = api.run(cfg, clock=SimulatedClock(), drives=drives, controller=ctl, sinks=[])
            finally:
                drives.shutdown()
            if res.reason != "completed":
                raise RuntimeError(f"{op}: the run ended {res.reason}: {res.safety_text}")
            return {f"cycle_{op}_us": np.diff(ctl.wall[: ctl.i]) * 1e-3,
                    f"cycle_{op}_cpu_us": np.diff(ctl.cpu[: ctl.i]) * 1e-3}
        if op != "real":
            raise ValueError(f"unknown loop step {op!r}")
        cfg = self._cfg(float(amount))
        sink = ArraySink(int(round(float(amount) / self.period)) + 16)
        drives = api.drives(cfg)
        try:
            res = api.run(cfg, clock=MonotonicClock(cfg.loop.spin), drives=drives, controller=self.controller,
                          sinks=[sink])
        finally:
            drives.shutdown()
        self.meta["reasons"].append(res.reason)
        rec = sink.records
        out = {f"real_{f}": np.asarray(rec[f], dtype=float)
               for f in ("lateness", "d_total", "d_compute", "d_read", "d_write")}
        out["real_missed"] = np.asarray(rec["missed"], dtype=bool)
        out["real_skipped"] = np.asarray(rec["skipped"], dtype=np.int64)
        return out

    def close(self) -> None:
        pass


class ControlSession:
    """controller.update() per kind, wall (perf_counter_ns) and this thread's CPU time (thread_time_ns:
    not inflated by preemption on a shared machine), ``control N``: the next N cycles.

    Every kind runs in its own closed loop on the sim backend (drives.read -> update -> drives.write,
    no loop runner), all advanced in blocks of BLOCK cycles in a rotating order (machine noise hits
    all kinds alike; each runs with warm caches); the cycle index continues from step to step, over
    at most ``--cycles`` cycles in all (the disturbance is prepared for them).
    """

    def __init__(self, api: Api, args) -> None:
        import dataclasses

        self.api = api
        self.names = list(args.kinds)
        self.total = args.cycles
        base = _cfg(api, args, (self.total + 10) * _cfg(api, args, 1.0).loop.period)
        self.meta: dict = {"design": [], "kinds": self.names}
        design = None
        self.loops = {}
        for kind in self.names:
            cfg = dataclasses.replace(base, controller=dataclasses.replace(base.controller, kind=kind))
            if kind != "computed_torque" and design is None:
                design = api.load_design(cfg, self.meta["design"].append)
            ctl = api.build_controller(cfg, design if kind != "computed_torque" else None)
            drives = api.drives(cfg)
            self.loops[kind] = (ctl, drives, api.new_records(1)[0])
            drives.configure()
            drives.activate()
            fb = drives.read()
            ctl.reset(np.array(fb.angle, dtype=float), 0.0)
        self.k = 0
        self.block = 0

    def step(self, op: str, amount: float) -> dict:
        if op != "control":
            raise ValueError(f"unknown control step {op!r}")
        n = min(int(amount), self.total - self.k)
        times = {kind: np.zeros(n) for kind in self.names}
        cpu_times = {kind: np.zeros(n) for kind in self.names}
        clock, cpu = time.perf_counter_ns, time.thread_time_ns
        names, k_first = self.names, self.k
        for k0 in range(k_first, k_first + n, BLOCK):
            b = self.block
            self.block += 1
            order = names[b % len(names):] + names[:b % len(names)]
            for kind in order:
                ctl, drives, rec = self.loops[kind]
                t, c = times[kind], cpu_times[kind]
                for k in range(k0, min(k0 + BLOCK, k_first + n)):
                    fb = drives.read()
                    t0 = clock()
                    c0 = cpu()
                    u = ctl.update(k, fb, rec)
                    c1 = cpu()
                    t1 = clock()
                    t[k - k_first] = (t1 - t0) * 1e-3
                    c[k - k_first] = (c1 - c0) * 1e-3
                    drives.write(u)
        self.k += n
        out = {f"update_{kind}_us": t for kind, t in times.items()}
        out.update({f"update_{kind}_cpu_us": c for kind, c in cpu_times.items()})
        return out

    def close(self) -> None:
        self.meta["tracking_end_m"] = {kind: float(np.hypot(*(rec["y"] - rec["r"])))
                                       for kind, (_, _, rec) in self.loops.items()}
        for _, drives, _ in self.loops.values():
            drives.shutdown()


def _check_root(root: Path) -> None:
    """Every loaded module of the project's packages comes from ``root``."""
    for name, mod in list(sys.modules.items()):
        if name.split(".")[0] in ("rtctrl", "drivers", "sim_hw") and getattr(mod, "__file__", None):
            f = Path(mod.__file__).resolve()
            if root not in f.parents:
                raise RuntimeError(f"probe: {name} was imported from {f}, not from {root}")


def _meta(api: Api, session) -> str:
    from threadpoolctl import threadpool_info

    return json.dumps({**session.meta, "api": api.name, "python": sys.version.split()[0], "pid": os.getpid(),
                       "blas_threads": [d.get("num_threads") for d in threadpool_info()]})


def serve(api: Api, session, root: Path | None) -> int:
    """Steps on request: one JSON line per step on stdin ``{"op", "amount", "out"}`` -> arrays to
    ``out`` (.npz) and one JSON line ``{"ok": ...}`` on the reply channel (the original stdout;
    anything the project prints goes to stderr). ``{"op": "quit", "out"}`` writes the meta."""
    reply = sys.stdout
    sys.stdout = sys.stderr

    def say(**kw) -> None:
        reply.write(json.dumps(kw) + "\n")
        reply.flush()

    if root is not None:
        _check_root(root)
    say(ok=True, op="ready")
    for line in sys.stdin:
        req = json.loads(line)
        try:
            if req["op"] == "quit":
                session.close()
                if root is not None:
                    _check_root(root)
                np.savez(req["out"], meta=_meta(api, session))
                say(ok=True, op="quit")
                return 0
            with threadpool_limits(1):
                out = session.step(req["op"], req["amount"])
            np.savez(req["out"], **out)
            say(ok=True, op=req["op"])
        except Exception as exc:  # noqa: BLE001 - reported to the parent, which stops
            import traceback
            traceback.print_exc()
            say(ok=False, op=req.get("op"), error=f"{type(exc).__name__}: {exc}")
            return 1
    return 1


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("what", choices=("loop", "control"))
    ap.add_argument("--serve", action="store_true", help="take steps from stdin (see serve())")
    ap.add_argument("--out", type=Path, help="one-shot: the .npz to write")
    ap.add_argument("--root", type=Path, help="the tree the packages must come from")
    ap.add_argument("--config", default=None, help="YAML config (default: the built-in defaults)")
    ap.add_argument("--set", action="append", default=[], help="config override key.path=value (repeatable)")
    ap.add_argument("--seconds", type=float, default=5.0, help="one-shot loop: real-clock run (s)")
    ap.add_argument("--cycles", type=int, default=5000,
                    help="one-shot loop: simulated-clock cycles; control: cycles per kind in all")
    ap.add_argument("--kinds", nargs="+", default=["mpc_ha_reference", "computed_torque"])
    args = ap.parse_args()
    api = Api()
    with threadpool_limits(1):
        session = LoopSession(api, args) if args.what == "loop" else ControlSession(api, args)
    root = args.root.resolve() if args.root is not None else None
    if args.serve:
        return serve(api, session, root)
    if args.out is None:
        ap.error("--out is required without --serve")
    steps = ([("null", args.cycles), ("sim", args.cycles), ("real", args.seconds)] if args.what == "loop"
             else [("control", args.cycles)])
    out: dict = {}
    with threadpool_limits(1):
        for op, amount in steps:
            out.update(session.step(op, amount))
    session.close()
    if root is not None:
        _check_root(root)
    np.savez(args.out, meta=_meta(api, session), **out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
