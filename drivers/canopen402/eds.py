"""The EDS of our CiA 402 drive (CiA 306), and the EDS / DCF a master is given (``drives.eds``).

:data:`SHIPPED_EDS` (``drivers/canopen402/rtctrl-drive.eds``, package data) is generated from
:func:`drivers.canopen402.objects.build_od` by :func:`eds_text` - one source of truth; a test
checks that the shipped file is byte for byte what the generator writes. Regenerate it after a
change of the object dictionary with::

    python -m drivers.canopen402.eds --write

The file is node-independent: the COB-IDs are written ``$NODEID+0x...`` (CiA 306), resolved
by the importer (``canopen.import_od(path, node_id)``). The default values are the drive's
power-on values; the PDO mapping the rtctrl master configures, and the self-protection
objects, are described in its [Comments] (:data:`COMMENTS`).

:func:`load` reads a vendor EDS or DCF for the master and checks that it describes the
objects the master uses (:data:`REQUIRED`); :func:`identity` gives the vendor id and product
code it declares, which the master compares with each node's 0x1018 at configure.
"""
from __future__ import annotations

import argparse
import configparser
import io
from pathlib import Path

import canopen
from canopen.objectdictionary import ODVariable
from canopen.objectdictionary.eds import export_eds

from drivers.canopen402 import objects as ob
from rtctrl.errors import ConfigError

#: The EDS shipped with the package (the emulated drive's; the default of ``drives.eds``).
SHIPPED_EDS = Path(__file__).resolve().parent / "rtctrl-drive.eds"

#: [FileInfo] of the shipped EDS. Dates are fixed (a generated file must not change by itself):
#: bump FileVersion and the modification date when the object dictionary changes.
FILE_INFO: dict[str, str] = {
    "FileName": SHIPPED_EDS.name,
    "FileVersion": "1",
    "FileRevision": "0",
    "EdsVersion": "4.0",
    "Description": "rtctrl emulated CiA 402 cyclic synchronous torque drive",
    "CreationDate": "12-17-2026",
    "CreationTime": "09:00AM",
    "CreatedBy": "rtctrl (drivers.canopen402.eds)",
    "ModificationDate": "12-17-2026",
    "ModificationTime": "09:00AM",
    "ModifiedBy": "rtctrl (drivers.canopen402.eds)",
}

#: [Comments] of the shipped EDS: what the default values alone do not say.
COMMENTS = """\
rtctrl emulated CiA 402 torque drive (sim_hw.emulated402); vendor id 0x00525443 is not CiA-assigned.
Default values are the power-on values. The PDO mapping the rtctrl master configures by SDO:
RPDO1 0x200+node, transmission type 1, 5 bytes: 0x6040 controlword u16 | 0x6071 target torque i16
(1/1000 of 0x6076) | 0x2000 master cycle counter u8 (+1 per RPDO the master packs, mod 256).
TPDO1 0x180+node, transmission type 1, 8 bytes: 0x6041 statusword u16 | 0x6064 position actual i32
(counts) | 0x6077 torque actual i16 (1/1000 of 0x6076). RPDO2 and TPDO2 disabled.
Self-protection (off at power-on): 0x1006 communication cycle period (us); 0x1400 sub 5 RPDO1 event
timer (ms): no RPDO1 within it -> EMCY 0x8250, RPDOs but no SYNC -> EMCY 0x8100; 0x2001 liveness
limit: that many SYNCs with an unchanged 0x2000 -> EMCY 0xFF01; reaction: 0x6007 abort connection
option (3 = quick stop, then 0x605A); all while OPERATION ENABLED.
A controlword written by SDO takes effect at once, without SYNC."""

#: (index, subindex, what) of every object the rtctrl master reads, writes or maps: a vendor EDS
#: must describe them all (0x2000 / 0x2001 are our manufacturer-specific liveness objects).
REQUIRED: tuple[tuple[int, int, str], ...] = (
    (ob.DEVICE_TYPE, 0, "device type"), (ob.IDENTITY, ob.ID_VENDOR, "vendor id"),
    (ob.IDENTITY, ob.ID_PRODUCT, "product code"), (ob.COB_ID_SYNC, 0, "COB-ID SYNC"),
    (ob.CYCLE_PERIOD, 0, "communication cycle period"), (ob.HEARTBEAT_TIME, 0, "producer heartbeat time"),
    (ob.RPDO_COMM, ob.PDO_EVENT_TIMER, "RPDO1 event timer"), (ob.MASTER_COUNTER, 0, "master cycle counter"),
    (ob.LIVENESS_LIMIT, 0, "master liveness limit"), (ob.ABORT_CONNECTION, 0, "abort connection option code"),
    (ob.CONTROLWORD, 0, "controlword"), (ob.STATUSWORD, 0, "statusword"),
    (ob.QUICK_STOP_OPTION, 0, "quick stop option code"), (ob.MODE, 0, "modes of operation"),
    (ob.MODE_DISPLAY, 0, "modes of operation display"), (ob.POSITION_ACTUAL, 0, "position actual value"),
    (ob.TARGET_TORQUE, 0, "target torque"), (ob.MAX_TORQUE, 0, "max torque"),
    (ob.RATED_TORQUE, 0, "motor rated torque"), (ob.TORQUE_ACTUAL, 0, "torque actual value"),
    (ob.ENCODER_RESOLUTION, 1, "encoder increments"), (ob.ENCODER_RESOLUTION, 2, "motor revolutions"),
) + tuple((comm + i, 1, "PDO COB-ID") for comm in (ob.RPDO_COMM, ob.TPDO_COMM) for i in range(ob.N_PDO))


def eds_text() -> str:
    """The shipped EDS as text: :func:`~drivers.canopen402.objects.build_od` (power-on defaults, node
    independent) written by canopen's EDS exporter with :data:`FILE_INFO` and :data:`COMMENTS`."""
    od = ob.build_od(1)
    od.comments = COMMENTS
    out = io.StringIO()
    export_eds(od, out, dict(FILE_INFO))        # (export_od takes no [FileInfo]: it would write the time of now)
    return out.getvalue()


def write(path: str | Path = SHIPPED_EDS) -> Path:
    """Write :func:`eds_text` to ``path`` (default: the shipped file); returns the path."""
    path = Path(path)
    path.write_text(eds_text())
    return path


def resolve(setting: str) -> Path:
    """The file ``drives.eds`` names: empty = :data:`SHIPPED_EDS`."""
    return Path(setting).expanduser() if setting.strip() else SHIPPED_EDS


def load(setting: str, node_id: int) -> canopen.ObjectDictionary:
    """The object dictionary of node ``node_id`` from the EDS / DCF ``drives.eds`` names (not RT).

    Raises :class:`ConfigError` naming ``drives.eds`` when the file cannot be read or parsed,
    or lacks an object of :data:`REQUIRED`.
    """
    path = resolve(setting)
    try:
        od = canopen.import_od(str(path), node_id)
    except (OSError, ValueError, KeyError, SyntaxError, configparser.Error, canopen.ObjectDictionaryError) as exc:
        # (a malformed EDS / DCF: configparser errors; an EPF: XML ParseError, a SyntaxError)
        raise ConfigError("drives.eds", f"cannot read the EDS / DCF {path}: {exc}") from None
    missing = [f"0x{index:04X} sub {sub} ({what})" for index, sub, what in REQUIRED if not _has(od, index, sub)]
    if missing:
        raise ConfigError("drives.eds", f"{path} does not describe {', '.join(missing)}, which the rtctrl master "
                          "uses (0x2000 / 0x2001: the manufacturer-specific liveness objects of "
                          f"{SHIPPED_EDS.name})")
    return od


def _has(od: canopen.ObjectDictionary, index: int, sub: int) -> bool:
    if index not in od:
        return False
    obj = od[index]
    return sub == 0 if isinstance(obj, ODVariable) else sub in obj


def identity(od: canopen.ObjectDictionary) -> tuple[int | None, int | None]:
    """``(vendor id, product code)`` an EDS declares: [DeviceInfo] VendorNumber / ProductNumber, else the
    default values of 0x1018 sub 1 / 2; None where it declares neither (not checked then)."""
    info = od.device_information
    ident = od[ob.IDENTITY] if ob.IDENTITY in od else None
    found = []
    for declared, sub in ((info.vendor_number, ob.ID_VENDOR), (info.product_number, ob.ID_PRODUCT)):
        if declared is None and ident is not None and not isinstance(ident, ODVariable) and sub in ident:
            declared = ident[sub].default
        found.append(declared)
    return found[0], found[1]


def main(argv: list[str] | None = None) -> int:
    """``python -m drivers.canopen402.eds [--write | --check]``: print, write or check the shipped EDS."""
    p = argparse.ArgumentParser(prog="python -m drivers.canopen402.eds", description=__doc__.splitlines()[0])
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--write", action="store_true", help=f"regenerate {SHIPPED_EDS}")
    mode.add_argument("--check", action="store_true", help="exit 1 when the shipped file is out of date")
    args = p.parse_args(argv)
    if args.write:
        print(write())
    elif args.check:
        if SHIPPED_EDS.read_text() != eds_text():
            print(f"{SHIPPED_EDS} is out of date: run python -m drivers.canopen402.eds --write")
            return 1
    else:
        print(eds_text(), end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
