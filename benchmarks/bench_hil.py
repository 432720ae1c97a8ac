"""HIL benchmark: our CiA 402 master + four emulated drives on a python-can virtual bus at 500 Hz.

Prints, side by side:

1. the real-time paced loop (absolute deadlines, MonotonicClock) with the
   emulated drives inline (stepped right after each SYNC) and in their own
   thread: read / write time per cycle (median, p99, max), lateness, frames
   per cycle, and the bus load those frames would have at 1 Mbit/s
   (worst-case stuffed frame lengths of the frames actually seen);
2. CPU per call of the master's hot path alone: ``read()`` and ``write()``
   with inline emulated drives on an in-memory bus pair (no virtual-bus frame
   copies), their ``poll()`` time subtracted (unpaced cycles; min / median of
   5 runs);
3. CPU per SYNC of the emulated drives' cyclic path (RPDO latch, 402 state,
   TPDO packing; plant step excluded and shown separately) against the same
   work done with ``canopen.LocalNode`` objects (Network.notify dispatch,
   PdoMap decoding, PdoVariable.raw + transmit for the TPDOs).

    python benchmarks/bench_hil.py            # ~20 s
    python benchmarks/bench_hil.py --quick    # ~8 s
"""
from __future__ import annotations

import argparse
import dataclasses
import queue
import struct
import sys
import time
import uuid
from pathlib import Path

import can
import canopen
import numpy as np
from threadpoolctl import threadpool_limits

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from drivers.canopen402 import CiA402DriveSet  # noqa: E402
from drivers.canopen402 import objects as ob  # noqa: E402
from drivers.canopen402 import protocol as pr  # noqa: E402
from drivers.canopen402.bus import frame_bits  # noqa: E402
from drivers.canopen402.codec import nmt_frame  # noqa: E402
from rtctrl import config  # noqa: E402
from rtctrl.assembly import build_plant, open_drives  # noqa: E402
from rtctrl.loop.clock import MonotonicClock  # noqa: E402
from sim_hw.emulated402 import Emulated402Drives  # noqa: E402

TS = 0.002


def _pct(x, q):
    return float(np.percentile(x, q)) * 1e6


def run_loop(emulate: str, cycles: int) -> dict:
    cfg = config.load(Path(__file__).resolve().parents[1] / "config" / "hil-virtual.yaml")
    cfg = dataclasses.replace(cfg, drives=dataclasses.replace(cfg.drives, emulate=emulate, read_timeout=0.001,
                                                              tpdo_timeout_cycles=10**6, heartbeat_consumer=60.0,
                                                              channel=f"bench-{uuid.uuid4().hex}"))
    listener = can.Bus(interface="virtual", channel=cfg.drives.channel)
    drives = open_drives(cfg)
    drives.configure()
    drives.activate()
    while listener.recv(0.0) is not None:
        pass
    emu = drives.owned[0]
    clock = MonotonicClock(spin=0.0002)
    d_read, d_write, late, emu_t, stale = (np.empty(cycles) for _ in range(5))
    u = np.zeros(4)             # hold still: the cost per cycle does not depend on the motion
    t0 = clock.now() + 0.01
    for k in range(cycles):
        deadline = t0 + k * TS
        wake = clock.wait_until(deadline)
        late[k] = wake - deadline
        a = time.perf_counter()
        fb = drives.read()
        b = time.perf_counter()
        if drives.state.name != "ACTIVE":
            raise SystemExit(f"{emulate}: drives left ACTIVE at cycle {k}: {list(drives.events)[-3:]}")
        drives.write(u)
        c = time.perf_counter()
        d_read[k], d_write[k] = b - a, c - b
        emu_t[k] = emu.sync_time
        stale[k] = fb.stale.max()
    drives.shutdown()
    frames = []
    while (m := listener.recv(0.0)) is not None:
        frames.append(m.dlc)
    listener.shutdown()
    bits = sum(frame_bits(n) for n in frames)
    return {"emulate": emulate, "read": d_read, "write": d_write, "late": late, "emu": emu_t,
            "frames_per_cycle": len(frames) / cycles, "load_1M": bits / cycles / 1e6 / TS,
            "stale_cycles": int((stale > 0).sum())}


class _NullPlant:
    """Constant plant: isolates the protocol cost from the dynamics."""

    def __init__(self):
        self.applied_torque = np.zeros(4)

    def step(self, u):
        self.applied_torque[:] = u

    def encoder_angles(self):
        return np.zeros(4)

    def drive_velocities(self):
        return np.zeros(4)

    def restart_disturbance(self):
        """No disturbance here."""


class _MemoryBus(can.BusABC):
    """One end of an in-process bus pair without copies: what one end sends, the other receives.

    python-can's virtual bus copies every frame for every receiver, which costs more than the
    master's own code; on this pair the master's CPU shows.
    """

    def __init__(self) -> None:
        super().__init__(channel="memory")
        self.rx: queue.SimpleQueue[can.Message] = queue.SimpleQueue()
        self.other: _MemoryBus | None = None

    @classmethod
    def pair(cls) -> tuple[_MemoryBus, _MemoryBus]:
        a, b = cls(), cls()
        a.other, b.other = b, a
        return a, b

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.other.rx.put(msg)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        try:
            return (self.rx.get_nowait() if timeout == 0.0 else self.rx.get(timeout=timeout)), False
        except queue.Empty:
            return None, False


class _TimedPeer:
    """The inline emulated drives, with the thread CPU time spent in their poll() summed in ``t``."""

    def __init__(self, emu):
        self.emu, self.t = emu, 0.0

    def poll(self):
        a = time.thread_time()
        self.emu.poll()
        self.t += time.thread_time() - a

    def stop(self):
        self.emu.stop()

    def close(self):
        self.emu.close()


def master_hot_path(cycles: int, runs: int = 5) -> tuple[list[float], list[float]]:
    """Sorted per-run CPU s per read() and per write() of the master alone: emulated drives inline on an
    in-memory bus pair, their poll() subtracted; unpaced, torque 0.01 N m on every drive."""
    cfg = config.default()
    d = dataclasses.replace(cfg.drives, backend="canopen402", tpdo_timeout_cycles=10**6, heartbeat_consumer=600.0)
    reads, writes = [], []
    for _ in range(runs):
        master_bus, drives_bus = _MemoryBus.pair()
        emu = Emulated402Drives(_NullPlant(), channel="memory", node_ids=d.node_ids, bus=drives_bus)
        emu.start()
        peer = _TimedPeer(emu)
        drives = CiA402DriveSet(d, period=TS, torque_limit=cfg.robot.u_max, peer=peer, owned=(peer,),
                                bus=master_bus)
        drives.configure()
        drives.activate()
        u = np.full(4, 0.01)
        r = w = 0.0
        for _ in range(cycles):
            peer.t = 0.0
            a = time.thread_time()
            drives.read()
            b = time.thread_time()
            polled = peer.t
            drives.write(u)
            c = time.thread_time()
            r += b - a - polled
            w += c - b - (peer.t - polled)
        if drives.state.name != "ACTIVE":
            raise SystemExit(f"hot path: drives left ACTIVE: {list(drives.events)[-3:]}")
        drives.shutdown()                       # closes the emulated drives and their bus end
        master_bus.shutdown()                   # given to the master: not closed by it
        reads.append(r / cycles)
        writes.append(w / cycles)
    return sorted(reads), sorted(writes)


def _master_frames(bus, k):
    for nid in (1, 2, 3, 4):
        bus.send(can.Message(arbitration_id=pr.COB_RPDO1 + nid,
                             data=ob.pdo_struct(ob.RPDO1_MAPPING).pack(0x0F, k % 100, k & 0xFF),
                             is_extended_id=False))
    bus.send(can.Message(arbitration_id=pr.COB_SYNC, data=b"", is_extended_id=False))


def cpu_ours(n: int) -> float:
    ch = f"cpu-{uuid.uuid4().hex}"
    master = can.Bus(interface="virtual", channel=ch)
    emu = Emulated402Drives(_NullPlant(), channel=ch)
    emu.handle(nmt_frame(pr.NMT_START))
    for d in emu.nodes:             # configure the documented mapping directly in the data store
        _set_mapping(d.local)
        d.reload()
    while master.recv(0.0) is not None:
        pass
    t = _cpu_per_cycle(master, n, emu.poll)
    emu.close()
    master.shutdown()
    return t


def _cpu_per_cycle(master, n: int, handle) -> float:
    """Thread CPU time of ``handle()`` per cycle of master frames (RPDO x 4 + SYNC)."""
    t = 0.0
    for k in range(n):
        _master_frames(master, k)
        a = time.thread_time()
        handle()
        t += time.thread_time() - a
        while master.recv(0.0) is not None:
            pass
    return t / n


def _set_mapping(local):
    """The documented mapping written straight into a LocalNode's data store (no SDO round trips)."""
    st = local.data_store
    for table, mapping in ((ob.RPDO_MAP, ob.RPDO1_MAPPING), (ob.TPDO_MAP, ob.TPDO1_MAPPING)):
        entries = st.setdefault(table, {})
        for s, e in enumerate(mapping, 1):
            entries[s] = struct.pack("<L", ob.map_entry(*e))
        entries[0] = bytes([len(mapping)])


def cpu_localnode(n: int) -> float:
    """The same cyclic work with canopen.LocalNode: Network.notify -> PdoMap.on_message; SYNC callback
    reads the RPDO variables and writes TPDO variables (PdoVariable.raw) + transmit()."""
    ch = f"cpu-{uuid.uuid4().hex}"
    master = can.Bus(interface="virtual", channel=ch)
    bus = can.Bus(interface="virtual", channel=ch)
    net = canopen.Network(bus)
    nodes = []
    for nid in (1, 2, 3, 4):
        node = canopen.LocalNode(nid, ob.build_od(nid))
        net.add_node(node)
        _set_mapping(node)
        node.tpdo.read(from_od=False)
        node.rpdo.read(from_od=False)
        node.rpdo.subscribe()
        nodes.append(node)

    def on_sync(can_id, data, ts):
        for node in nodes:
            rp, tp = node.rpdo[1], node.tpdo[1]
            _cw, tq = rp["Controlword"].raw, rp["Target torque"].raw
            tp["Statusword"].raw = 0x1237
            tp["Position actual value"].raw = 12345
            tp["Torque actual value"].raw = tq
            tp.transmit()

    net.subscribe(pr.COB_SYNC, on_sync)

    def dispatch():
        while (m := bus.recv(0.0)) is not None:
            net.notify(m.arbitration_id, m.data, m.timestamp)

    t = _cpu_per_cycle(master, n, dispatch)
    bus.shutdown()
    master.shutdown()
    return t


def plant_step_time(n: int) -> float:
    plant = build_plant(config.default())
    u = np.full(4, 0.01)
    a = time.thread_time()
    for _ in range(n):
        plant.step(u)
        plant.encoder_angles()
        plant.drive_velocities()
    return (time.thread_time() - a) / n


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer cycles")
    args = ap.parse_args(argv)
    cycles = 1500 if args.quick else 5000
    with threadpool_limits(1):
        rows = [run_loop(mode, cycles) for mode in ("inline", "thread")]
        n = 1000 if args.quick else 3000
        hot_read, hot_write = master_hot_path(n)
        ours, theirs, plant = cpu_ours(n), cpu_localnode(n), plant_step_time(n)
    print(f"HIL at {1 / TS:.0f} Hz, {cycles} cycles, master + 4 emulated CiA 402 drives, virtual bus, one process")
    print(f"{'emulated drives':16s} {'read med/p99/max us':>22s} {'write med/p99/max us':>23s} "
          f"{'emu/SYNC med us':>16s} {'late p99/max us':>17s} {'frames/cyc':>10s} {'load@1M':>8s} {'stale':>6s}")
    for r in rows:
        print(f"{r['emulate']:16s} {_pct(r['read'], 50):7.0f}/{_pct(r['read'], 99):6.0f}/{r['read'].max() * 1e6:6.0f} "
              f"{_pct(r['write'], 50):8.0f}/{_pct(r['write'], 99):6.0f}/{r['write'].max() * 1e6:6.0f} "
              f"{_pct(r['emu'], 50):16.0f} {_pct(r['late'], 99):8.0f}/{r['late'].max() * 1e6:7.0f} "
              f"{r['frames_per_cycle']:10.2f} {r['load_1M']:7.1%} {r['stale_cycles']:6d}")
    print("  (inline: write includes the drives' SYNC handling and the plant step; thread: they run in their "
          "own thread, read waits for the TPDOs)")
    print(f"master hot path CPU per call (in-memory bus, emulated drives' poll excluded, min/median of "
          f"{len(hot_read)} runs): "
          f"read {hot_read[0] * 1e6:.1f}/{hot_read[len(hot_read) // 2] * 1e6:.1f} us   "
          f"write {hot_write[0] * 1e6:.1f}/{hot_write[len(hot_write) // 2] * 1e6:.1f} us")
    print(f"CPU per SYNC, 4 drives, protocol only: ours {ours * 1e6:.0f} us   canopen LocalNode path "
          f"{theirs * 1e6:.0f} us   ({theirs / ours:.1f}x);  plant step + sensors {plant * 1e6:.0f} us")
    return 0


if __name__ == "__main__":
    sys.exit(main())
