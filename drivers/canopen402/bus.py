"""Bus budget: frame lengths with worst-case bit stuffing, load per cycle, the config check.

A classic CAN frame with an 11-bit identifier and ``n`` data bytes has
``34 + 8n`` bits exposed to bit stuffing (SOF, identifier, RTR, IDE, r0, DLC,
data, CRC) and 13 fixed-form bits (CRC delimiter, ACK slot + delimiter, 7 bit
EOF, 3 bit intermission). Stuffing inserts at most one bit per 4 after the
first (Davis, Burns, Bril, Lukkien 2007), so the worst case is::

    bits(n) = 8n + 47 + floor((34 + 8n - 1) / 4)     (55 bits for n = 0, 135 for n = 8)
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from rtctrl.errors import BusConfigError, ConfigError

if TYPE_CHECKING:
    from drivers.settings import DrivesConfig


def frame_bits(n_bytes: int, worst_case_stuffing: bool = True) -> int:
    """Bits on the wire of one classic 11-bit-identifier frame with ``n_bytes`` data bytes
    (:class:`BusConfigError` beyond 0..8)."""
    if not 0 <= n_bytes <= 8:
        raise BusConfigError(f"classic CAN carries 0..8 data bytes, got {n_bytes}")
    exposed = 34 + 8 * n_bytes
    return exposed + 13 + ((exposed - 1) // 4 if worst_case_stuffing else 0)


@dataclass(frozen=True)
class BusBudget:
    """Cyclic traffic of one control period."""

    frames: float        # frames per cycle (SYNC + RPDOs + TPDOs + heartbeat share)
    bits: float          # worst-case bits per cycle
    period: float        # s
    bitrate: int         # bit/s

    @property
    def busy_time(self) -> float:
        """Seconds of bus time per cycle."""
        return self.bits / self.bitrate

    @property
    def load(self) -> float:
        """Fraction of the bus the cyclic traffic occupies."""
        return self.busy_time / self.period


def cycle_budget(period: float, bitrate: int, n_drives: int, rpdo_bytes: int, tpdo_bytes: int,
                 heartbeat: float) -> BusBudget:
    """Worst-case traffic of one cycle: 1 SYNC + n RPDO + n TPDO + the heartbeats' share (period / heartbeat)."""
    hb_frames = n_drives * period / heartbeat
    frames = 1 + 2 * n_drives + hb_frames
    bits = (frame_bits(0) + n_drives * (frame_bits(rpdo_bytes) + frame_bits(tpdo_bytes))
            + hb_frames * frame_bits(1))
    return BusBudget(frames, bits, period, bitrate)


def check_budget(budget: BusBudget, bus_load_max: float) -> None:
    """Raise :class:`BusConfigError` naming loop.period and drives.bitrate when the traffic does not fit."""
    if budget.load > bus_load_max:
        raise BusConfigError(
            f"loop.period={budget.period:g} s with drives.bitrate={budget.bitrate} bit/s: "
            f"{budget.frames:.2f} frames per cycle need {budget.bits:.0f} bits worst case = "
            f"{budget.busy_time * 1e3:.3g} ms = {budget.load:.1%} of the bus, above "
            f"drives.bus_load_max={bus_load_max:g}; lengthen loop.period or raise drives.bitrate")


def check_config(settings: DrivesConfig, period: float) -> BusBudget | None:
    """The bus check of a configuration (for rtctrl.config): the canopen402 backend's cyclic frames must
    fit ``drives.bus_load_max`` of ``drives.bitrate`` at the control ``period`` s; raises
    :class:`BusConfigError`. Returns the budget (None for other backends)."""
    d = settings
    if d.backend != "canopen402":
        return None
    from drivers.canopen402 import objects as ob

    budget = cycle_budget(period, d.bitrate, len(d.node_ids), ob.pdo_struct(ob.RPDO1_MAPPING).size,
                          ob.pdo_struct(ob.TPDO1_MAPPING).size, d.heartbeat_producer)
    check_budget(budget, d.bus_load_max)
    return budget


def check_cob_ids(settings: DrivesConfig) -> None:
    """The SYNC's COB-ID (``drives.sync_cob_id``) must be no identifier the configured nodes use in the
    predefined connection set (NMT, EMCY, PDOs, SDO, heartbeat): on a real bus a SYNC of node 1's TPDO1
    identifier (0x181) would be read as node 1's feedback. Raises :class:`ConfigError` naming the key
    (canopen402 only)."""
    if settings.backend != "canopen402":
        return
    from drivers.canopen402 import protocol as pr

    bases = {"EMCY": pr.COB_EMCY, "TPDO1": pr.COB_TPDO1, "RPDO1": pr.COB_RPDO1, "TPDO2": pr.COB_TPDO2,
             "RPDO2": pr.COB_RPDO2, "SDO response": pr.COB_SDO_TX, "SDO request": pr.COB_SDO_RX,
             "heartbeat": pr.COB_HEARTBEAT}
    sync = settings.sync_cob_id
    for node in settings.node_ids:
        for name, base in bases.items():
            if sync == base + node:
                raise ConfigError("drives.sync_cob_id", f"0x{sync:03X} is the {name} identifier of node {node} "
                                  f"(0x{base:03X} + node): give the SYNC an identifier of its own")
