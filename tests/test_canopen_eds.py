"""The shipped EDS of the emulated drive, the master's ``drives.eds`` and its identity check.

The EDS is generated from ``build_od`` (one source of truth) and read back by canopen's own EDS
import (an independent parser). The identity check runs our master against emulated drives on a
real python-can virtual bus (inline, simulated clock), as tests/test_canopen_master.py does.
"""
from __future__ import annotations

import dataclasses
import uuid

import canopen
import pytest
from canopen.objectdictionary import ODVariable

from drivers.canopen402 import CiA402DriveSet
from drivers.canopen402 import eds
from drivers.canopen402 import objects as ob
from rtctrl import config
from rtctrl.assembly import build_plant
from rtctrl.errors import ConfigError, DriveError
from sim_hw.emulated402 import Emulated402Drives

TS = 0.002


def _variables(od: canopen.ObjectDictionary) -> dict[tuple[int, int], ODVariable]:
    out = {}
    for index in od:
        obj = od[index]
        for var in ([obj] if isinstance(obj, ODVariable) else [obj[s] for s in obj]):
            out[(var.index, var.subindex)] = var
    return out


def test_shipped_eds_is_what_the_generator_writes():
    assert eds.SHIPPED_EDS.read_text() == eds.eds_text(), \
        "drivers/canopen402/rtctrl-drive.eds is out of date: python -m drivers.canopen402.eds --write"
    assert eds.main(["--check"]) == 0


@pytest.mark.parametrize("node_id", [1, 42])
def test_canopen_imports_the_shipped_eds_object_for_object(node_id):
    """canopen's EDS parser reads every object of build_od back: type, access, default (the COB-IDs
    relative to the node id), PDO mappability; [DeviceInfo] with identity, baud rates and PDO counts."""
    od = canopen.import_od(str(eds.SHIPPED_EDS), node_id)
    want, got = _variables(ob.build_od(node_id)), _variables(od)
    assert got.keys() == want.keys()
    for key, w in want.items():
        g = got[key]
        assert (g.data_type, g.access_type, g.default, g.pdo_mappable) == \
               (w.data_type, w.access_type, w.default, w.pdo_mappable), f"0x{key[0]:04X} sub {key[1]}"
    assert od[ob.RPDO_COMM][1].default == 0x200 + node_id
    assert od[ob.TPDO_COMM + 1][1].default == 0x80000280 + node_id          # TPDO2 disabled (bit 31)
    info = od.device_information
    assert (info.vendor_number, info.product_number, info.revision_number) == \
           (ob.VENDOR_ID, ob.PRODUCT_CODE, ob.REVISION_NUMBER)
    assert info.allowed_baudrates == {10_000, 20_000, 50_000, 125_000, 250_000, 500_000, 800_000, 1_000_000}
    assert (info.nr_of_RXPDO, info.nr_of_TXPDO) == (2, 2)
    assert [od[ob.IDENTITY][s].default for s in (1, 2, 3)] == [ob.VENDOR_ID, ob.PRODUCT_CODE, ob.REVISION_NUMBER]
    # the self-protection and liveness objects of the timing issue, and the cycle period
    assert od[ob.MASTER_COUNTER].pdo_mappable and od[ob.MASTER_COUNTER].data_type == canopen.objectdictionary.UNSIGNED8
    assert od[ob.LIVENESS_LIMIT].default == 0 and od[ob.ABORT_CONNECTION].default == 1
    assert od[ob.CYCLE_PERIOD].unit == "us" and od[ob.RPDO_COMM][ob.PDO_EVENT_TIMER].name == "Event timer"
    # the mapping the master configures is documented in the comments
    assert "0x6040 controlword u16 | 0x6071 target torque i16" in od.comments and "0x2000" in od.comments


def test_the_emulated_drive_answers_an_sdo_read_of_its_identity():
    channel = f"eds-{uuid.uuid4().hex}"
    with Emulated402Drives(build_plant(config.default()), channel=channel, node_ids=(7,)) as emu:
        emu.start()
        net = canopen.Network()
        net.connect(interface="virtual", channel=channel)
        try:
            node = canopen.BaseNode402(7, str(eds.SHIPPED_EDS))
            net.add_node(node)
            ident = node.sdo[ob.IDENTITY]
            assert [ident[s].raw for s in range(5)] == [4, ob.VENDOR_ID, ob.PRODUCT_CODE, ob.REVISION_NUMBER, 7]
        finally:
            net.disconnect()


def _strip_object(text: str, index: int) -> str:
    """The EDS ``text`` without object ``index`` (its sections and its line in the object lists)."""
    out, skip = [], False
    for line in text.splitlines(keepends=True):
        if line.startswith("["):
            skip = line.upper().startswith(f"[{index:04X}")
        if not skip and line.strip() != f"{line.split('=')[0]}=0x{index:04X}":
            out.append(line)
    return "".join(out)


def test_load_refuses_an_unreadable_or_incomplete_eds(tmp_path):
    with pytest.raises(ConfigError) as exc:
        eds.load(str(tmp_path / "missing.eds"), 1)
    assert exc.value.key == "drives.eds" and "missing.eds" in str(exc.value)
    bad = tmp_path / "bad.eds"
    bad.write_text("[1000\nthis is no EDS")
    with pytest.raises(ConfigError) as exc:
        eds.load(str(bad), 1)
    assert exc.value.key == "drives.eds" and "bad.eds" in str(exc.value)
    partial = tmp_path / "vendor.eds"
    partial.write_text(_strip_object(eds.eds_text(), ob.MASTER_COUNTER))
    assert ob.MASTER_COUNTER not in canopen.import_od(str(partial), 1)
    with pytest.raises(ConfigError) as exc:
        eds.load(str(partial), 1)
    assert exc.value.key == "drives.eds" and "0x2000 sub 0 (master cycle counter)" in str(exc.value)
    assert "0x2001" not in exc.value.reason.split("which")[0]       # only what is missing is named
    assert eds.load("", 3)[ob.RPDO_COMM][1].default == 0x203         # "" = the shipped EDS


def test_identity_comes_from_device_info_else_from_the_identity_defaults(tmp_path):
    assert eds.identity(ob.build_od(1)) == (ob.VENDOR_ID, ob.PRODUCT_CODE)
    od = ob.build_od(1, vendor_id=0x11, product_code=0x22)
    od.device_information.vendor_number = od.device_information.product_number = None
    assert eds.identity(od) == (0x11, 0x22)
    text = "".join(line for line in eds.eds_text().splitlines(keepends=True)
                   if not line.startswith(("VendorNumber=", "ProductNumber=")))
    path = tmp_path / "no-device-info-ids.eds"
    path.write_text(text)
    assert eds.identity(canopen.import_od(str(path), 1)) == (ob.VENDOR_ID, ob.PRODUCT_CODE)


def test_drives_eds_setting_must_name_a_file(tmp_path):
    cfg = config.default()
    with pytest.raises(ConfigError) as exc:
        dataclasses.replace(cfg.drives, eds=str(tmp_path / "nope.dcf")).validate()
    assert exc.value.key == "eds" and "nope.dcf" in str(exc.value)
    dataclasses.replace(cfg.drives, eds=str(eds.SHIPPED_EDS)).validate()


# ----------------------------------------------------------------------------- the master's identity check
class Clock:
    def __init__(self) -> None:
        self.t = 100.0

    def __call__(self) -> float:
        return self.t


def _master(eds_setting: str = "", **emulated):
    """Our master and four inline emulated drives (``emulated``: their identity) on a fresh virtual bus."""
    cfg = config.default()
    d = dataclasses.replace(cfg.drives, backend="canopen402", channel=f"id-{uuid.uuid4().hex}", eds=eds_setting)
    clock = Clock()
    emu = Emulated402Drives(build_plant(cfg), channel=d.channel, node_ids=d.node_ids, rated_torque=d.rated_torque,
                            counts_per_rev=d.counts_per_rev, heartbeat=d.heartbeat_producer, clock=clock, **emulated)
    emu.start()
    return CiA402DriveSet(d, period=TS, torque_limit=cfg.robot.u_max, peer=emu, owned=(emu,), clock=clock), emu


def test_configure_refuses_a_drive_with_another_product_code():
    drives, _emu = _master(product_code=0x00000403)
    try:
        with pytest.raises(ConfigError) as exc:
            drives.configure()
    finally:
        drives.shutdown()
    text = str(exc.value)
    assert exc.value.key == "drives.eds"
    assert "node 1" in text and "product code 0x00000403 (expected 0x00000402)" in text
    assert "vendor id" not in text and str(eds.SHIPPED_EDS) in text


def test_configure_follows_a_vendor_eds_and_checks_its_identity(tmp_path):
    vendor = tmp_path / "vendor.dcf"
    vendor.write_text(eds.eds_text().replace(f"VendorNumber={ob.VENDOR_ID}", "VendorNumber=0x000000AB"))
    drives, _emu = _master(str(vendor), vendor_id=0xAB)  # the drives this EDS describes
    try:
        drives.configure()
        drives.activate()
        assert drives.state.name == "ACTIVE"
    finally:
        drives.shutdown()
    drives, _emu = _master(str(vendor))                  # our drives, the vendor's EDS
    try:
        with pytest.raises(ConfigError) as exc:
            drives.configure()
    finally:
        drives.shutdown()
    assert "node 1 reports vendor id 0x00525443 (expected 0x000000AB)" in str(exc.value)
    assert str(vendor) in str(exc.value)


def test_a_drive_without_identity_object_is_named():
    """A node that aborts the SDO read of 0x1018 (the generated EDS's drives did: 0x06020000)."""
    drives, emu = _master()
    for node in emu.nodes:
        del node.local.object_dictionary[ob.IDENTITY]
    try:
        with pytest.raises(DriveError) as exc:
            drives.configure()
    finally:
        drives.shutdown()
    assert "node 1" in str(exc.value) and "0x1018" in str(exc.value) and "0x06020000" in str(exc.value)
