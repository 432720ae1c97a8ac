"""The ``drives`` configuration section (light module: no python-can / canopen import).

Two backends, chosen by ``backend``:

* ``sim``: in-process, steps the ``sim_hw`` plant one period per cycle;
* ``canopen402``: a CiA 402 master over a python-can interface (SYNC, PDO,
  NMT, heartbeat, EMCY; SDO setup of cyclic synchronous torque mode 10).
  ``emulate`` starts emulated CiA 402 drives (``sim_hw.emulated402``) on the
  same channel in this process, for hardware-in-the-loop runs on a virtual bus
  (``rtctrl emulate`` runs them in a process of their own).

The drives protect themselves: the master configures on each one the RPDO1
deadline monitoring (``command_timeout``, CiA 301 event timer 0x1400 sub 5),
the master liveness limit (``liveness_cycles``, 0x2001) and the abort
connection option 0x6007 = quick stop (see :mod:`drivers.canopen402.objects`).
``eds`` names the drives' EDS / DCF (default: the shipped one of the emulated drive),
whose identity the master checks on every node.
:func:`check_timeouts` is the cross-section rule (control period, loop command age).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from drivers.registry import BACKENDS
from rtctrl.errors import ConfigError
from rtctrl.schema import setting


@dataclass(frozen=True)
class DrivesConfig:
    """Drive backend, CAN bus, CANopen node parameters and fault detection limits."""

    backend: str = setting("sim", doc="drive backend: sim = in-process plant; canopen402 = CiA 402 drives over CAN",
                           choices=tuple(BACKENDS))
    interface: str = setting("virtual", doc="python-can interface name (virtual, socketcan, pcan, kvaser, ...)")
    channel: str = setting("rtctrl0", doc="python-can channel (virtual: any name shared by the bus peers; "
                           "socketcan: can0, ...)")
    bitrate: int = setting(1_000_000, unit="bit/s", doc="CAN bit rate; the frames of one cycle must fit "
                           "bus_load_max of it", gt=0, le=1_000_000)
    node_ids: tuple[int, ...] = setting((1, 2, 3, 4), doc="CANopen node id of drive 1..4 (in robot drive order)",
                                        ge=1, le=127)
    rated_torque: float = setting(0.25, unit="N m", doc="motor rated torque 0x6076 at the arm: the unit of target "
                                  "torque 0x6071 and torque actual 0x6077 is 1/1000 of it; checked against the "
                                  "drives (0x6076 holds mN m in 32 bits)", gt=0, le=4_294_967.295)
    counts_per_rev: int = setting(1_048_576, unit="counts/rev", doc="position actual 0x6064 counts per arm "
                                  "revolution (0x608F, 32 bits); checked against the drives", gt=0, le=2**32 - 1)
    heartbeat_producer: float = setting(0.1, unit="s", doc="heartbeat producer time written to each drive (0x1017)",
                                        gt=0.0, le=65.535)
    heartbeat_consumer: float = setting(0.25, unit="s", doc="no heartbeat from a drive for this long = heartbeat "
                                        "loss (fault); must exceed heartbeat_producer (0x1016 holds ms in 16 "
                                        "bits)", gt=0.0, le=65.535)
    sync_cob_id: int = setting(0x80, doc="COB-ID of the SYNC frame the master sends each cycle (0x1005); none "
                               "of the nodes' own identifiers (EMCY, PDO, SDO, heartbeat: checked)",
                               ge=1, le=0x7FF)
    tpdo_timeout_cycles: int = setting(3, unit="cycles", doc="a drive whose TPDO is missing this many consecutive "
                                       "cycles is faulted (event 'timeout')", ge=1)
    read_timeout: float = setting(0.0005, unit="s", doc="longest wait in read() for this cycle's TPDOs (real "
                                  "drives answer a SYNC within ~0.5 ms); a TPDO arriving later counts as missed",
                                  ge=0.0)
    bus_load_max: float = setting(0.6, unit="1", doc="largest accepted worst-case bus load of the cyclic frames "
                                  "(SYNC + RPDO + TPDO + heartbeats, with worst-case bit stuffing)", gt=0.0, le=1.0)
    max_velocity: float = setting(20.0, unit="rad/s", doc="an encoder step larger than max_velocity x period "
                                  "between two fresh samples is implausible (fault 'encoder jump')", gt=0.0)
    sdo_timeout: float = setting(0.5, unit="s", doc="SDO response timeout during configuration", gt=0.0, le=60.0)
    boot_timeout: float = setting(2.0, unit="s", doc="configure(): wait this long for every node's heartbeat",
                                  gt=0.0, le=600.0)
    enable_timeout: float = setting(1.0, unit="s", doc="activate() / fault_reset(): wait this long for the CiA "
                                    "402 state machine to reach its target", gt=0.0, le=600.0)
    command_timeout: float = setting(0.2, unit="s", doc="drive-side command timeout: a drive in OPERATION "
                                     "ENABLED that receives no RPDO (or no SYNC) for this long quick-stops by "
                                     "itself and sends EMCY 0x8250 (0x8100 for SYNC); written as the RPDO1 event "
                                     "timer 0x1400 sub 5 in whole ms; must exceed 2 x loop.period and "
                                     "loop.max_command_age", gt=0.0, le=65.535)
    liveness_cycles: int = setting(3, unit="SYNCs", doc="a drive in OPERATION ENABLED that receives this many "
                                   "consecutive SYNCs with an unchanged master cycle counter (RPDO1 byte 4, "
                                   "object 0x2000) quick-stops by itself and sends EMCY 0xFF01 (a SYNC producer "
                                   "running on while the control loop is stuck); written to 0x2001", ge=1, le=255)
    eds: str = setting("", doc="EDS or DCF file of the drives (CiA 306) that the canopen402 master reads the object "
                       "dictionary from; at configure it checks each node's identity 0x1018 (vendor id, product "
                       "code) against it. Empty = the shipped EDS of the emulated drive "
                       "(drivers/canopen402/rtctrl-drive.eds)")
    emulate: str = setting("none", doc="start emulated CiA 402 drives on the same channel in this process: none; "
                           "inline = stepped by the master right after its SYNC (deterministic, one thread); "
                           "thread = served by their own thread", choices=("none", "inline", "thread"))

    def validate(self) -> None:
        if len(self.node_ids) != 4:
            raise ConfigError("node_ids", f"must list 4 node ids (one per drive), got {len(self.node_ids)}")
        if len(set(self.node_ids)) != len(self.node_ids):
            raise ConfigError("node_ids", f"must be distinct, got {list(self.node_ids)}")
        if self.heartbeat_consumer <= self.heartbeat_producer:
            raise ConfigError("heartbeat_consumer", f"must be > heartbeat_producer ({self.heartbeat_producer:g} s),"
                              f" got {self.heartbeat_consumer:g}")
        if self.emulate != "none" and self.backend != "canopen402":
            raise ConfigError("emulate", f"needs backend canopen402, got backend {self.backend}")
        if self.eds.strip() and not Path(self.eds).expanduser().is_file():
            raise ConfigError("eds", f"no EDS / DCF file {self.eds}")
        if round(self.command_timeout * 1000) < 1:
            raise ConfigError("command_timeout", f"is written in whole ms (0x1400 sub 5): must be >= 0.001 s, "
                              f"got {self.command_timeout:g}")


def check_timeouts(drives: DrivesConfig, period: float, max_command_age: float) -> None:
    """The cross-section timing rules of the canopen402 backend (for rtctrl.config; a no-op for the others).

    ``drives.command_timeout`` (the drives' own deadline) must exceed two control periods
    ``period`` s (one late cycle must not stop the drives) and ``max_command_age`` s (the loop's
    own stop rule, loop.max_command_age, acts first). Raises :class:`ConfigError` naming
    ``drives.command_timeout``.
    """
    if drives.backend != "canopen402":
        return
    timeout = round(drives.command_timeout * 1000) / 1000      # what the drives get (whole ms)
    if timeout <= 2 * period:
        raise ConfigError("drives.command_timeout", f"{timeout:g} s must be > 2 x loop.period = "
                          f"{2 * period:g} s (one late cycle must not stop the drives)")
    if timeout <= max_command_age:
        raise ConfigError("drives.command_timeout", f"{timeout:g} s must be > loop.max_command_age = "
                          f"{max_command_age:g} s (the loop's own stop rule must act before the drives' one)")
