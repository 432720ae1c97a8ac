"""Configuration of the CiA 402 drives over NMT and SDO, before the cycle starts (nothing here is RT).

Uses the ``canopen`` package (public API only): NMT (reset communication, wait
for every boot-up, start all nodes, wait for their operational heartbeats) and
SDO through ``RemoteNode`` with the object dictionary of the EDS / DCF ``drives.eds``
(default: the shipped EDS of our emulated drive, :mod:`drivers.canopen402.eds`). Per node,
:func:`setup_node` checks the identity 0x1018 (vendor id, product code) against the
EDS, the device type (CiA 402), the motor rated torque
0x6076 and the encoder resolution 0x608F against ``drives.rated_torque`` /
``drives.counts_per_rev``; writes the heartbeat producer time 0x1017, COB-ID
SYNC 0x1005, cycle period 0x1006 (the control period in us), quick stop option
0x605A = 2, abort connection option 0x6007 = 3 (quick stop), master liveness
limit 0x2001 (``drives.liveness_cycles``), max torque 0x6072 (the torque limit),
mode of operation 0x6060 = 10 (cyclic synchronous torque; 0x6061 read back);
maps RPDO1 / TPDO1 as in :mod:`drivers.canopen402.objects` (transmission type 1,
RPDO1 event timer 0x1400 sub 5 = ``drives.command_timeout`` in ms, RPDO2 / TPDO2
disabled) with ``PdoMap.save()`` and reads the mapping and the event timer back. At the end the
canopen notifier thread is stopped: the master's cyclic path owns the bus.
"""
from __future__ import annotations

import threading
import time
from typing import TYPE_CHECKING, Any

import can
import canopen

from drivers.canopen402 import eds
from drivers.canopen402 import objects as ob
from drivers.canopen402 import protocol as pr
from drivers.canopen402.state402 import QS_OPTION_RAMP_TO_DISABLED
from rtctrl.errors import ConfigError, DriveError, DriveTimeoutError

if TYPE_CHECKING:
    from drivers.settings import DrivesConfig

#: canopen's notifier receive timeout (s): bounds how long stopping the notifier takes
_NOTIFIER_CYCLE = 0.01


#: Bus options per python-can interface. ``udp_multicast`` (CAN frames as UDP datagrams to the multicast
#: group ``drives.channel``, between processes): time to live 0, so that no frame ever leaves the host
#: (looped back to the local members only, never sent on a network); inside a private network namespace
#: it needs the loopback up and a multicast route on it (see :mod:`rtctrl.commands.emulate`).
BUS_OPTIONS: dict[str, dict[str, Any]] = {"udp_multicast": {"hop_limit": 0}}


def bus_options(interface: str) -> dict[str, Any]:
    """The extra python-can ``Bus`` arguments for ``interface`` (:data:`BUS_OPTIONS`)."""
    return dict(BUS_OPTIONS.get(interface, {}))


def multicast_source(group: str, port: int = 43113) -> str | None:
    """The local address this host would send datagrams to multicast ``group`` from, when that is not
    the loopback (None: loopback only, or no route at all). Our udp_multicast frames never leave the
    host (time to live 0), but joining the group on a real interface announces the membership (IGMP)
    on that network: a private network namespace with the route on ``lo`` avoids even that."""
    import ipaddress
    import socket

    try:
        family, _type, _proto, _name, address = socket.getaddrinfo(group, port, type=socket.SOCK_DGRAM)[0]
        with socket.socket(family, socket.SOCK_DGRAM) as sock:
            sock.connect(address)
            local = ipaddress.ip_address(sock.getsockname()[0])
    except (OSError, ValueError):
        return None
    return None if local.is_loopback or local.is_unspecified else str(local)


def open_bus(settings: DrivesConfig) -> can.BusABC:
    """The python-can bus of ``drives.interface`` / ``drives.channel``; :class:`DriveError` if it cannot open."""
    try:
        return can.Bus(interface=settings.interface, channel=settings.channel, bitrate=settings.bitrate,
                       **bus_options(settings.interface))
    except (can.CanError, OSError, ValueError, ImportError) as exc:
        hint = (" (udp_multicast needs msgpack and a multicast route, e.g. `ip route add 224.0.0.0/4 dev lo` "
                "in a private network namespace)" if settings.interface == "udp_multicast" else "")
        raise DriveError(f"cannot open CAN bus drives.interface={settings.interface} "
                         f"drives.channel={settings.channel}: {exc}{hint}") from None


def configure_drives(bus: can.BusABC, settings: DrivesConfig, *, period: float, max_torque_permille: int) -> None:
    """Boot and set up every node of ``settings.node_ids`` on ``bus``; they end NMT operational.

    ``period`` s is written as the cycle period 0x1006, ``max_torque_permille`` as 0x6072.
    Raises :class:`DriveTimeoutError` (no boot-up / operational heartbeat within
    ``drives.boot_timeout``, SDO timeout), :class:`ConfigError` (``drives.eds`` unreadable or
    incomplete, a node's identity differs from it, rated torque or encoder resolution differ
    from the settings), :class:`DriveError` (anything else refused).
    """
    ods = {nid: eds.load(settings.eds, nid) for nid in settings.node_ids}     # before touching the bus
    network = canopen.Network(bus)
    network.NOTIFIER_CYCLE = _NOTIFIER_CYCLE
    node_ids = tuple(settings.node_ids)
    booted = {nid: threading.Event() for nid in node_ids}
    started = {nid: threading.Event() for nid in node_ids}

    def on_heartbeat(cid: int, data: bytearray, ts: float) -> None:
        if data[0] == pr.NMT_BOOT_UP:
            booted[cid - pr.COB_HEARTBEAT].set()
        elif data[0] == pr.NMT_OPERATIONAL:
            started[cid - pr.COB_HEARTBEAT].set()

    for nid in node_ids:
        network.subscribe(pr.COB_HEARTBEAT + nid, on_heartbeat)
    network.connect()
    try:
        nodes = {}
        for nid in node_ids:
            node = canopen.RemoteNode(nid, ods[nid])
            node.sdo.RESPONSE_TIMEOUT = settings.sdo_timeout
            network.add_node(node)
            nodes[nid] = node
            node.nmt.send_command(pr.NMT_RESET_COMMUNICATION)     # -> boot-up
        _wait_all(booted, settings, "boot-up after NMT reset communication")
        for nid, node in nodes.items():
            setup_node(node, nid, settings, period=period, max_torque_permille=max_torque_permille)
        network.nmt.send_command(pr.NMT_START)                    # all nodes
        _wait_all(started, settings, "operational heartbeat after NMT start")
    except canopen.SdoCommunicationError as exc:
        raise DriveTimeoutError(f"SDO configuration failed: {exc} (drives.sdo_timeout={settings.sdo_timeout:g} s)"
                                ) from None
    except canopen.SdoAbortedError as exc:
        raise DriveError(f"SDO configuration refused by a drive: {exc}") from None
    finally:
        if network.notifier is not None:
            network.notifier.stop()                               # the cyclic path owns the bus from here
            network.notifier = None


def _wait_all(events: dict[int, threading.Event], settings: DrivesConfig, what: str) -> None:
    deadline = time.monotonic() + settings.boot_timeout
    for nid, ev in events.items():
        if not ev.wait(max(0.0, deadline - time.monotonic())):
            raise DriveTimeoutError(f"node {nid} sent no {what} within drives.boot_timeout="
                                    f"{settings.boot_timeout:g} s (drives.channel={settings.channel})")


def check_identity(node: canopen.RemoteNode, nid: int, settings: DrivesConfig) -> None:
    """Compare node ``nid``'s vendor id and product code (0x1018 sub 1 / 2, SDO upload) with those its
    EDS declares (:func:`drivers.canopen402.eds.identity`); :class:`ConfigError` naming ``drives.eds``,
    the node and both values on a mismatch, :class:`DriveError` when the node refuses the read."""
    expected = eds.identity(node.object_dictionary)
    found = []
    for sub in (ob.ID_VENDOR, ob.ID_PRODUCT):
        try:
            found.append(node.sdo[ob.IDENTITY][sub].raw)
        except canopen.SdoAbortedError as exc:
            raise DriveError(f"node {nid} refused the SDO read of its identity 0x1018 sub {sub} ({exc}): "
                             "not a CiA 301 device, or not the drive drives.eds describes") from None
    names = ("vendor id", "product code")
    wrong = [(name, want, got) for name, want, got in zip(names, expected, found)
             if want is not None and want != got]
    if wrong:
        said = ", ".join(f"{name} 0x{got:08X} (expected 0x{want:08X})" for name, want, got in wrong)
        raise ConfigError("drives.eds", f"node {nid} reports {said} in 0x1018, which {eds.resolve(settings.eds)} "
                          "does not describe: another drive at this node id (drives.node_ids), or the wrong "
                          "EDS / DCF")


def setup_node(node: canopen.RemoteNode, nid: int, settings: DrivesConfig, *, period: float,
               max_torque_permille: int) -> None:
    """Check node ``nid``'s identity and scaling, write its parameters, map and verify RPDO1 / TPDO1 (SDO)."""
    sdo = node.sdo
    check_identity(node, nid, settings)
    device_type = sdo[ob.DEVICE_TYPE].raw
    if device_type & 0xFFFF != ob.DEVICE_PROFILE_402:
        raise DriveError(f"node {nid} is not a CiA 402 drive (device type 0x{device_type:08X})")
    rated = sdo[ob.RATED_TORQUE].raw
    if abs(rated - settings.rated_torque * 1000) > 0.5:
        raise ConfigError("drives.rated_torque", f"{settings.rated_torque:g} N m, but node {nid} reports motor "
                          f"rated torque 0x6076 = {rated} mN m")
    res = sdo[ob.ENCODER_RESOLUTION]
    cpr = res[1].raw / max(res[2].raw, 1)
    if cpr != settings.counts_per_rev:
        raise ConfigError("drives.counts_per_rev", f"{settings.counts_per_rev}, but node {nid} reports "
                          f"0x608F = {cpr:g} counts/rev")
    sdo[ob.HEARTBEAT_TIME].raw = round(settings.heartbeat_producer * 1000)
    sdo[ob.COB_ID_SYNC].raw = settings.sync_cob_id
    sdo[ob.CYCLE_PERIOD].raw = round(period * 1e6)
    sdo[ob.QUICK_STOP_OPTION].raw = QS_OPTION_RAMP_TO_DISABLED     # quick stop -> SWITCH ON DISABLED once stopped
    sdo[ob.ABORT_CONNECTION].raw = pr.ABORT_QUICK_STOP             # RPDO / SYNC timeout, stuck master: quick stop
    sdo[ob.LIVENESS_LIMIT].raw = settings.liveness_cycles
    sdo[ob.MAX_TORQUE].raw = max_torque_permille
    sdo[ob.MODE].raw = ob.MODE_CST
    if sdo[ob.MODE_DISPLAY].raw != ob.MODE_CST:
        raise DriveError(f"node {nid} did not enter mode 10 (cyclic synchronous torque): 0x6061 = "
                         f"{sdo[ob.MODE_DISPLAY].raw}")
    timeout_ms = round(settings.command_timeout * 1000)
    for pdos, number, cob, mapping, timer in ((node.rpdo, 1, pr.COB_RPDO1 + nid, ob.RPDO1_MAPPING, timeout_ms),
                                              (node.tpdo, 1, pr.COB_TPDO1 + nid, ob.TPDO1_MAPPING, None),
                                              (node.rpdo, 2, pr.COB_RPDO2 + nid, (), None),
                                              (node.tpdo, 2, pr.COB_TPDO2 + nid, (), None)):
        pdo = pdos[number]
        pdo.clear()
        for index, sub, _bits in mapping:
            pdo.add_variable(index, sub)
        pdo.cob_id = cob
        pdo.trans_type = pr.TRANS_SYNC_EVERY
        pdo.event_timer = timer                                     # RPDO1: deadline monitoring (ms)
        pdo.enabled = bool(mapping)
        pdo.save()
    for pdos, mapping in ((node.rpdo, ob.RPDO1_MAPPING), (node.tpdo, ob.TPDO1_MAPPING)):
        pdos[1].read()
        got = tuple((v.index, v.subindex, v.length) for v in pdos[1].map)
        if got != mapping or not pdos[1].enabled or pdos[1].trans_type != pr.TRANS_SYNC_EVERY:
            raise DriveError(f"node {nid}: PDO mapping read back as {got}, expected {mapping}")
    timer_back = sdo[ob.RPDO_COMM][ob.PDO_EVENT_TIMER].raw
    if timer_back != timeout_ms:
        raise DriveError(f"node {nid}: RPDO1 event timer 0x1400 sub 5 read back as {timer_back} ms, expected "
                         f"{timeout_ms} ms (drives.command_timeout)")
