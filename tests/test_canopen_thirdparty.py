"""A third-party CANopen master (the ``canopen`` package) drives our emulated CiA 402 drives.

Real python-can virtual bus; the emulated drives serve it from their own
thread. The master uses only canopen's public API and the shipped EDS file
(drivers/canopen402/rtctrl-drive.eds, read by canopen's EDS parser): NMT, SDO
upload of the power-on PDO configuration, PDO remapping with ``PdoMap.save``,
mode of operation, the 402 state machine of ``BaseNode402`` over TPDO
statuswords, SYNC-driven PDO exchange.
"""
from __future__ import annotations

import dataclasses
import math
import time
import uuid

import can
import canopen
import numpy as np

from drivers.canopen402 import objects as ob
from drivers.canopen402.eds import SHIPPED_EDS
from drivers.canopen402.state402 import S402
from rtctrl import config
from rtctrl.assembly import build_plant
from sim_hw.emulated402 import Emulated402Drives

RATED = 0.25            # N m, emulated drives' 0x6076
CPR = 1_048_576         # counts/rev


def _plant():
    cfg = config.default()
    cfg = dataclasses.replace(cfg, disturbance=dataclasses.replace(cfg.disturbance, enabled=False))
    return build_plant(cfg)


def _wait(predicate, timeout=3.0, what="condition"):
    """Bounded wait (a guard against hanging, not a timing assertion)."""
    end = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < end, f"timed out waiting for {what}"
        time.sleep(0.002)


def test_basenode402_enables_emulated_drive_and_exchanges_pdos():
    channel = f"tp-{uuid.uuid4().hex}"
    plant = _plant()
    with Emulated402Drives(plant, channel=channel, rated_torque=RATED, counts_per_rev=CPR,
                           heartbeat=0.05) as emu:
        emu.start()
        net = canopen.Network()
        net.connect(interface="virtual", channel=channel)
        try:
            node = canopen.BaseNode402(1, str(SHIPPED_EDS))
            net.add_node(node)
            node.nmt.state = "PRE-OPERATIONAL"
            node.nmt.wait_for_heartbeat(2.0)
            assert node.sdo[ob.DEVICE_TYPE].raw & 0xFFFF == 402
            assert node.sdo[ob.RATED_TORQUE].raw == 250
            # The device's power-on mapping, uploaded by SDO.
            node.tpdo.read()
            node.rpdo.read()
            assert [v.index for v in node.tpdo[1].map] == [ob.STATUSWORD, ob.MODE_DISPLAY]
            assert [v.index for v in node.rpdo[1].map] == [ob.CONTROLWORD, ob.MODE]
            # Remap with canopen's own PdoMap API (SDO downloads to 0x1400/0x1600/0x1800/0x1A00).
            tp, rp = node.tpdo[1], node.rpdo[1]
            tp.clear()
            for index in (ob.STATUSWORD, ob.POSITION_ACTUAL, ob.TORQUE_ACTUAL):
                tp.add_variable(index)
            tp.trans_type, tp.enabled = 1, True
            tp.save()
            rp.clear()
            for index in (ob.CONTROLWORD, ob.TARGET_TORQUE):
                rp.add_variable(index)
            rp.trans_type, rp.enabled = 1, True
            rp.save()
            node.setup_402_state_machine(read_pdos=True)
            assert [v.index for v in node.tpdo[1].map] == [ob.STATUSWORD, ob.POSITION_ACTUAL, ob.TORQUE_ACTUAL]
            assert node.tpdo[1].length == 64 and node.rpdo[1].length == 32

            node.op_mode = "CYCLIC SYNCHRONOUS TORQUE"
            assert node.op_mode == "CYCLIC SYNCHRONOUS TORQUE"
            assert emu.node(1).mode_display == ob.MODE_CST

            net.sync.start(0.004)
            rp.start(0.004)
            node.nmt.state = "OPERATIONAL"
            _wait(lambda: emu.node(1).nmt == 5, what="NMT operational")
            node.state = "OPERATION ENABLED"          # 402 transitions 2, 3, 4 over TPDO statuswords
            assert node.state == "OPERATION ENABLED"
            assert emu.node(1).state == S402.OPERATION_ENABLED
            for other in (2, 3, 4):                   # untouched nodes stay disabled, torque-free
                assert emu.node(other).state == S402.SWITCH_ON_DISABLED

            pos0 = tp["Position actual value"].raw
            rp["Target torque"].raw = 200             # 200 permille of 0.25 N m = 0.05 N m
            _wait(lambda: tp["Torque actual value"].raw == 200, what="torque actual = target")
            assert plant.applied_torque[0] == 0.05 and not plant.applied_torque[1:].any()
            _wait(lambda: tp["Position actual value"].raw != pos0, what="the arm to move")

            rp["Target torque"].raw = 0
            node.state = "SWITCH ON DISABLED"
            assert emu.node(1).state == S402.SWITCH_ON_DISABLED
            net.sync.stop()
            rp.stop()
            # After the last SYNC the TPDO position equals the plant's encoder angle in counts.
            _wait(lambda: tp.timestamp is not None and time.time() - tp.timestamp > 0.05, what="bus quiet")
            expect = round(plant.encoder_angles()[0] * CPR / (2 * math.pi))
            assert tp["Position actual value"].raw == expect
            assert node.sdo[ob.POSITION_ACTUAL].raw == expect   # SDO read of the same object agrees
        finally:
            net.disconnect()


def test_remote_node_sdo_refuses_bad_mapping(tmp_path):
    """The SDO server aborts a mapping of a non-mappable object and a non-synchronous transmission type."""
    channel = f"tp-{uuid.uuid4().hex}"
    with Emulated402Drives(_plant(), channel=channel, node_ids=(5,)) as emu:
        emu.start()
        net = canopen.Network()
        net.connect(interface="virtual", channel=channel)
        try:
            node = net.add_node(5, ob.build_od(5))
            try:
                node.sdo[ob.TPDO_MAP][1].raw = ob.map_entry(ob.RATED_TORQUE, 0, 32)
                raise AssertionError("mapping 0x6076 was accepted")
            except canopen.SdoAbortedError as exc:
                assert exc.code == 0x06040041
            try:
                node.sdo[ob.TPDO_COMM][2].raw = 255
                raise AssertionError("transmission type 255 was accepted")
            except canopen.SdoAbortedError as exc:
                assert exc.code == 0x06090030
            node.sdo[ob.HEARTBEAT_TIME].raw = 20
            assert emu.node(5).hb_period == 0.02        # applied to the cyclic producer
            assert np.isclose(node.sdo[ob.HEARTBEAT_TIME].raw, 20)
        finally:
            net.disconnect()


def test_dropped_sync_drops_every_tpdo_of_the_node():
    """A fault decision covers all of a node's TPDOs of one SYNC (TPDO1 and TPDO2 here)."""
    from sim_hw.faults import FaultInjector

    channel = f"tp-{uuid.uuid4().hex}"
    faults = FaultInjector()
    with Emulated402Drives(_plant(), channel=channel, faults=faults) as emu:
        emu.start()
        net = canopen.Network()
        net.connect(interface="virtual", channel=channel)
        try:
            node = net.add_node(1, ob.build_od(1))
            node.tpdo.read()
            tp2 = node.tpdo[2]
            tp2.clear()
            tp2.add_variable(ob.STATUSWORD)
            tp2.cob_id, tp2.trans_type, tp2.enabled = 0x281, 1, True
            tp2.save()
            node.nmt.send_command(0x01)
            _wait(lambda: emu.node(1).nmt == 5, what="NMT operational")
        finally:
            net.disconnect()
        emu.stop()                                   # from here the test steps the drives itself
        bus = can.Bus(interface="virtual", channel=channel)
        try:
            def sync_and_collect():
                bus.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
                emu.poll()
                ids = []
                while (m := bus.recv(0.0)) is not None:
                    ids.append(m.arbitration_id)
                return sorted(i for i in ids if i in (0x181, 0x281))

            assert sync_and_collect() == [0x181, 0x281]
            faults.drop_tpdo(1, 1)
            assert sync_and_collect() == []
            assert sync_and_collect() == [0x181, 0x281]
        finally:
            bus.shutdown()


def test_basenode402_enables_emulated_drive_by_sdo_alone():
    """No SYNC producer and no PDO: canopen's BaseNode402 on the shipped EDS writes the controlword and
    reads the statusword by SDO (its fallback without a PDO configuration); the emulated drive follows
    each controlword at once, as a real drive does, and ends a quick stop (0x605A = 2) by its own clock."""
    channel = f"tp-{uuid.uuid4().hex}"
    with Emulated402Drives(_plant(), channel=channel, rated_torque=RATED, counts_per_rev=CPR) as emu:
        emu.start()
        net = canopen.Network()
        net.connect(interface="virtual", channel=channel)
        try:
            node = canopen.BaseNode402(1, str(SHIPPED_EDS))
            net.add_node(node)
            node.nmt.wait_for_heartbeat(2.0)
            assert node.nmt.state == "PRE-OPERATIONAL"          # SDO only: no PDO is exchanged
            node.op_mode = "CYCLIC SYNCHRONOUS TORQUE"          # 0x6060 by SDO, 0x6061 read back by SDO
            node.state = "OPERATION ENABLED"                    # transitions 2, 3, 4 by SDO
            assert node.state == "OPERATION ENABLED"
            assert emu.node(1).state == S402.OPERATION_ENABLED and emu.sync_count == 0
            assert node.sdo[ob.STATUSWORD].raw & 0x6F == 0x27
            node.state = "SWITCH ON DISABLED"
            assert emu.node(1).state == S402.SWITCH_ON_DISABLED
            node.state = "OPERATION ENABLED"
            node.sdo[ob.CONTROLWORD].raw = 0x0002               # quick stop (11) ...
            _wait(lambda: node.sdo[ob.STATUSWORD].raw & 0x4F == 0x40, what="SWITCH ON DISABLED (12)")
            assert emu.sync_count == 0
        finally:
            net.disconnect()

