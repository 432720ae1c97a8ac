"""One silent-master trial of the emulated CiA 402 drives on their own thread (real clock).

Used by ``tests/test_canopen_master.py`` (the drives react by themselves, never early) and by
``benchmarks/bench_drive_reaction.py`` (how late they react on this host, in periods).
"""
from __future__ import annotations

import dataclasses
import struct
import time
import uuid

import can
import numpy as np

from drivers.canopen402 import CiA402DriveSet
from rtctrl import config
from rtctrl.assembly import build_plant
from sim_hw.emulated402 import Emulated402Drives

#: EMCY payload: error code, error register, statusword after the reaction (manufacturer bytes 3-4)
EMCY = "<HBH3x"


@dataclasses.dataclass(frozen=True)
class Reaction:
    """One drive's reaction to the silent master: its last command on the bus and its EMCY."""

    node_id: int
    t_last_rpdo: float          # s, bus timestamp of the last RPDO1 the drive received
    t_emcy: float               # s, bus timestamp of its EMCY
    emcy: tuple[int, int, int]  # error code, error register, statusword

    @property
    def delay(self) -> float:
        """s, last RPDO to EMCY: the drive's timeout plus how late it acted."""
        return self.t_emcy - self.t_last_rpdo


def silent_master_reactions(priority: int, cycles: int = 20) -> tuple[config.Config, list[Reaction]]:
    """Enable four emulated drives (served by their own thread at SCHED_FIFO ``priority``, 0 = not
    real-time), cycle the master ``cycles`` times at the default period, then fall silent (a stalled
    control loop) and wait for every drive's self-protection reaction. Returns the config used and one
    :class:`Reaction` per drive, from a bus listener's frame timestamps."""
    cfg = config.default()
    channel = f"m-{uuid.uuid4().hex}"
    dcfg = dataclasses.replace(cfg.drives, backend="canopen402", channel=channel, read_timeout=0.2)
    cfg = dataclasses.replace(cfg, drives=dcfg, disturbance=dataclasses.replace(cfg.disturbance, enabled=False))
    listener = can.Bus(interface="virtual", channel=channel)
    emu = Emulated402Drives(build_plant(cfg), channel=channel, node_ids=dcfg.node_ids,
                            rated_torque=dcfg.rated_torque, counts_per_rev=dcfg.counts_per_rev,
                            heartbeat=dcfg.heartbeat_producer)
    emu.start(priority)
    drives = CiA402DriveSet(dcfg, period=cfg.loop.period, torque_limit=cfg.robot.u_max, owned=(emu,))
    try:
        drives.configure()
        drives.activate()
        for _ in range(cycles):
            drives.read()
            drives.write(np.zeros(4))
        # the master falls silent here; the 5 s only guards against drives that never react
        end = time.monotonic() + 5.0
        while len(emu.reactions) < len(dcfg.node_ids):
            assert time.monotonic() < end, "the drives did not react"
            time.sleep(0.005)
        frames = []
        while (msg := listener.recv(0.0)) is not None:
            frames.append(msg)
    finally:
        drives.shutdown()
        listener.shutdown()
    reactions = []
    for n in dcfg.node_ids:
        last = max(m.timestamp for m in frames if m.arbitration_id == 0x200 + n)
        emcy = [m for m in frames if m.arbitration_id == 0x80 + n]
        assert len(emcy) == 1, f"node {n}: {len(emcy)} EMCY frames"
        reactions.append(Reaction(n, last, emcy[0].timestamp, struct.unpack(EMCY, bytes(emcy[0].data))))
    return cfg, reactions
