"""CANopen (CiA 301) protocol constants, named once for both sides of the bus.

Light module (no python-can / canopen import). Used by the master
(:mod:`drivers.canopen402.master`, :mod:`.setup`, :mod:`.codec`), the object
dictionary (:mod:`.objects`) and the emulated drives (:mod:`sim_hw.emulated402`).

Predefined connection set (11-bit COB-IDs; "+ node" = plus the node id 1..127)::

    NMT           0x000          master -> all: command, node id (0 = all nodes)
    SYNC          0x080          master -> all (the default; drives.sync_cob_id / 0x1005)
    EMCY          0x080 + node
    TPDO1 / 2     0x180 / 0x280 + node
    RPDO1 / 2     0x200 / 0x300 + node
    SDO           0x580 + node (server -> client), 0x600 + node (client -> server)
    heartbeat     0x700 + node   one byte: NMT state
"""
from __future__ import annotations

# --------------------------------------------------------------------------- COB-IDs
COB_NMT = 0x000
COB_SYNC = 0x080                # default COB-ID SYNC (0x1005)
COB_EMCY = 0x080                # + node
COB_TPDO1 = 0x180               # + node
COB_RPDO1 = 0x200               # + node
COB_TPDO2 = 0x280               # + node
COB_RPDO2 = 0x300               # + node
COB_SDO_TX = 0x580              # + node: SDO server (drive) -> client (master)
COB_SDO_RX = 0x600              # + node: SDO client (master) -> server (drive)
COB_HEARTBEAT = 0x700           # + node
COB_ID_MASK = 0x7FF             # 11-bit identifier bits of a COB-ID object
MAX_NODE_ID = 127

# --------------------------------------------------------------------------- NMT
NMT_START = 0x01                # -> operational
NMT_STOP = 0x02                 # -> stopped
NMT_ENTER_PRE_OPERATIONAL = 0x80
NMT_RESET_NODE = 0x81           # reset application (+ communication), then boot-up
NMT_RESET_COMMUNICATION = 0x82  # communication objects 0x1000-0x1FFF to defaults, then boot-up
NMT_ALL_NODES = 0               # node id field of an NMT command addressed to every node

#: NMT states as a heartbeat reports them
NMT_BOOT_UP = 0
NMT_STOPPED = 4
NMT_OPERATIONAL = 5
NMT_PRE_OPERATIONAL = 127

#: state an NMT command leads to (the resets end in a boot-up, then pre-operational)
NMT_TARGET_STATE: dict[int, int] = {NMT_START: NMT_OPERATIONAL, NMT_STOP: NMT_STOPPED,
                                    NMT_ENTER_PRE_OPERATIONAL: NMT_PRE_OPERATIONAL}

# --------------------------------------------------------------------------- PDO
PDO_DISABLED = 0x80000000       # COB-ID bit 31: PDO not valid
TRANS_SYNC_EVERY = 1            # transmission type 1: synchronous, every SYNC
TRANS_SYNC_MAX = 240            # 1..240: synchronous, every n-th SYNC (above: event driven / RTR)
PDO_MAX_BITS = 64               # classic CAN: 8 data bytes

# --------------------------------------------------------------------------- EMCY
# Frame (8 bytes): 0-1 error code u16 | 2 error register 0x1001 u8 | 3-7 manufacturer-specific
# (our drives: 3-4 statusword 0x6041 after the reaction, u16; 5-7 zero).
EMCY_NO_ERROR = 0x0000          # error reset / no error
EMCY_OVER_CURRENT = 0x2310      # continuous over-current (device side)
EMCY_COMMUNICATION = 0x8100     # communication, generic; our drives: SYNC timeout (RPDOs arrive, no SYNC
#                                 applies them within the RPDO1 event timer), as CANopenNode reports it
EMCY_PDO_LENGTH = 0x8210        # PDO not processed due to length error
EMCY_RPDO_TIMEOUT = 0x8250      # RPDO timeout: no RPDO1 within its event timer 0x1400 sub 5 (deadline monitoring)
EMCY_LIVENESS = 0xFF01          # manufacturer-specific: master cycle counter 0x2000 unchanged for 0x2001 SYNCs
ERR_REG_GENERIC = 0x01          # error register 0x1001 bit 0
ERR_REG_CURRENT = 0x02          # error register 0x1001 bit 1
ERR_REG_COMMUNICATION = 0x10    # error register 0x1001 bit 4

#: names of the error codes above (event texts)
EMCY_NAMES: dict[int, str] = {
    EMCY_OVER_CURRENT: "continuous over-current",
    EMCY_COMMUNICATION: "SYNC timeout",
    EMCY_PDO_LENGTH: "PDO length error",
    EMCY_RPDO_TIMEOUT: "RPDO timeout",
    EMCY_LIVENESS: "master cycle counter stuck",
}

# --------------------------------------------------------------------------- CAN error frames
# SocketCAN reports the controller's errors as error frames (python-can: ``is_error_frame``), the
# error class in the identifier bits (linux/can/error.h); other interfaces' error frames carry
# identifiers of their own (vendor-specific).
CAN_ERR_BUSOFF = 0x040          # the controller went bus-off: it neither sends nor receives

# --------------------------------------------------------------------------- CiA 402 abort connection
#: Abort connection option code 0x6007: the drive's reaction to a communication failure (RPDO / SYNC
#: timeout, stuck master cycle counter) while OPERATION ENABLED.
ABORT_NO_ACTION = 0
ABORT_FAULT = 1                 # fault signal: FAULT REACTION ACTIVE -> FAULT (the CiA 402 power-on default)
ABORT_DISABLE_VOLTAGE = 2       # -> SWITCH ON DISABLED
ABORT_QUICK_STOP = 3            # quick stop, then as quick stop option code 0x605A says (what the master writes)

# --------------------------------------------------------------------------- SDO abort codes
ABORT_NOT_MAPPABLE = 0x06040041  # object cannot be mapped to the PDO
ABORT_PDO_LENGTH = 0x06040042    # number and length of the mapped objects exceed the PDO length
ABORT_VALUE_RANGE = 0x06090030   # value range of the parameter exceeded

__all__ = [name for name in dir() if name.isupper()]
