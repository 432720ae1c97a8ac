"""The CiA 402 power state machine: statusword decoding, controlword commands.

One table serves both sides of the bus: the master (:func:`state_of`,
:func:`command_towards`) and the emulated device (:func:`device_transition`,
:data:`STATUSWORD`).

States and statusword (0x6041) bits 0-6 (RTSO, SO, OE, F, VE, QS, SOD);
mask / value as CiA 402 (same as ``canopen.profiles.p402.State402.SW_MASK``)::

    NOT READY TO SWITCH ON   xxxx xxxx x0xx 0000   mask 0x4F value 0x00
    SWITCH ON DISABLED       xxxx xxxx x1xx 0000   mask 0x4F value 0x40
    READY TO SWITCH ON       xxxx xxxx x01x 0001   mask 0x6F value 0x21
    SWITCHED ON              xxxx xxxx x01x 0011   mask 0x6F value 0x23
    OPERATION ENABLED        xxxx xxxx x01x 0111   mask 0x6F value 0x27
    QUICK STOP ACTIVE        xxxx xxxx x00x 0111   mask 0x6F value 0x07
    FAULT REACTION ACTIVE    xxxx xxxx x0xx 1111   mask 0x4F value 0x0F
    FAULT                    xxxx xxxx x0xx 1000   mask 0x4F value 0x08

Controlword (0x6040) commands, bits 7 (fault reset), 3 (EO), 2 (QS, active
low), 1 (EV), 0 (SO)::

    shutdown          0xxx x110  0x0006   transitions 2, 6, 8
    switch on         0xxx 0111  0x0007   3 (and 5 = disable operation from OE)
    enable operation  0xxx 1111  0x000F   4, 16 (3+4 from READY TO SWITCH ON)
    disable voltage   0xxx xx0x  0x0000   7, 9, 10, 12
    quick stop        0xxx x01x  0x0002   7, 10, 11
    fault reset       0->1 edge of bit 7  0x0080   15 (FAULT -> SWITCH ON DISABLED)

Automatic transitions of the device: 0/1 at power-up (-> SWITCH ON
DISABLED), 13 on a fault (any -> FAULT REACTION ACTIVE, torque off), 14 at
the end of the fault reaction (-> FAULT, at the next SYNC), 12 after a quick
stop with quick stop option code 0x605A in 1..4 (-> SWITCH ON DISABLED at the
next SYNC; with 5..8 the drive stays in QUICK STOP ACTIVE).
"""
from __future__ import annotations

from enum import IntEnum


class S402(IntEnum):
    """CiA 402 power states."""

    NOT_READY = 0
    SWITCH_ON_DISABLED = 1
    READY_TO_SWITCH_ON = 2
    SWITCHED_ON = 3
    OPERATION_ENABLED = 4
    QUICK_STOP_ACTIVE = 5
    FAULT_REACTION_ACTIVE = 6
    FAULT = 7


#: (mask, value) of the statusword per state.
SW_MASK: dict[S402, tuple[int, int]] = {
    S402.NOT_READY: (0x4F, 0x00),
    S402.SWITCH_ON_DISABLED: (0x4F, 0x40),
    S402.READY_TO_SWITCH_ON: (0x6F, 0x21),
    S402.SWITCHED_ON: (0x6F, 0x23),
    S402.OPERATION_ENABLED: (0x6F, 0x27),
    S402.QUICK_STOP_ACTIVE: (0x6F, 0x07),
    S402.FAULT_REACTION_ACTIVE: (0x4F, 0x0F),
    S402.FAULT: (0x4F, 0x08),
}

SW_VOLTAGE_ENABLED = 0x0010
SW_REMOTE = 0x0200
SW_TARGET_FOLLOWED = 0x1000  # CST mode: the drive follows the target torque

#: Statusword the emulated device reports per state (bit 9 remote always set,
#: bit 4 voltage enabled while the power stage is on, bit 12 in OPERATION ENABLED).
STATUSWORD: dict[S402, int] = {
    S402.NOT_READY: 0x0000,
    S402.SWITCH_ON_DISABLED: 0x0040 | SW_REMOTE,
    S402.READY_TO_SWITCH_ON: 0x0021 | SW_REMOTE,
    S402.SWITCHED_ON: 0x0023 | SW_VOLTAGE_ENABLED | SW_REMOTE,
    S402.OPERATION_ENABLED: 0x0027 | SW_VOLTAGE_ENABLED | SW_REMOTE | SW_TARGET_FOLLOWED,
    S402.QUICK_STOP_ACTIVE: 0x0007 | SW_VOLTAGE_ENABLED | SW_REMOTE,
    S402.FAULT_REACTION_ACTIVE: 0x000F | SW_VOLTAGE_ENABLED | SW_REMOTE,
    S402.FAULT: 0x0008 | SW_REMOTE,
}

CW_SHUTDOWN = 0x0006
CW_SWITCH_ON = 0x0007
CW_ENABLE_OPERATION = 0x000F
CW_DISABLE_VOLTAGE = 0x0000
CW_QUICK_STOP = 0x0002
CW_FAULT_RESET = 0x0080

#: Quick stop option code 0x605A: 2 = slow down on the quick stop ramp, then SWITCH ON DISABLED
#: (what the master writes); the codes in QS_OPTIONS_TO_DISABLED end in SWITCH ON DISABLED
#: (transition 12), 5..8 stay in QUICK STOP ACTIVE.
QS_OPTION_RAMP_TO_DISABLED = 2
QS_OPTIONS_TO_DISABLED = range(1, 5)

_ORDER = (S402.OPERATION_ENABLED, S402.SWITCHED_ON, S402.READY_TO_SWITCH_ON, S402.QUICK_STOP_ACTIVE,
          S402.FAULT_REACTION_ACTIVE, S402.FAULT, S402.SWITCH_ON_DISABLED, S402.NOT_READY)


def state_of(statusword: int) -> S402:
    """The power state a statusword reports."""
    for state in _ORDER:
        mask, value = SW_MASK[state]
        if statusword & mask == value:
            return state
    return S402.NOT_READY


def is_fault(statusword: int) -> bool:
    """Statusword bit 3 (fault) set: FAULT or FAULT REACTION ACTIVE."""
    return (statusword & 0x4F) in (0x08, 0x0F)


def command_towards(state: S402, target: S402) -> int | None:
    """The controlword that moves a drive in ``state`` one step towards ``target``.

    ``target`` is OPERATION_ENABLED (enable), READY_TO_SWITCH_ON (disable the
    power stage) or SWITCH_ON_DISABLED. Returns None when the drive must get
    there by itself (NOT READY, FAULT REACTION ACTIVE) or needs a fault reset (FAULT).
    """
    if state in (S402.NOT_READY, S402.FAULT_REACTION_ACTIVE, S402.FAULT):
        return None
    if target == S402.SWITCH_ON_DISABLED:
        return CW_DISABLE_VOLTAGE
    if target == S402.READY_TO_SWITCH_ON:
        return CW_DISABLE_VOLTAGE if state == S402.QUICK_STOP_ACTIVE else CW_SHUTDOWN
    # towards OPERATION ENABLED
    if state in (S402.SWITCH_ON_DISABLED,):
        return CW_SHUTDOWN
    if state == S402.READY_TO_SWITCH_ON:
        return CW_SWITCH_ON
    if state == S402.QUICK_STOP_ACTIVE:
        return CW_DISABLE_VOLTAGE
    return CW_ENABLE_OPERATION


def device_transition(state: S402, controlword: int, previous_cw: int) -> S402:
    """Device side: the state after applying ``controlword`` (``previous_cw`` for the fault-reset edge).

    Only controlword-driven transitions; the automatic ones (0, 1, 13, 14, 12
    after a quick stop) belong to the device's cyclic logic.
    """
    if controlword & 0x80:
        if state == S402.FAULT and not previous_cw & 0x80:
            return S402.SWITCH_ON_DISABLED                      # 15
        return state
    if state in (S402.NOT_READY, S402.FAULT_REACTION_ACTIVE, S402.FAULT):
        return state
    if not controlword & 0x02:                                  # disable voltage
        return S402.SWITCH_ON_DISABLED                          # 7, 9, 10, 12
    if not controlword & 0x04:                                  # quick stop
        if state == S402.OPERATION_ENABLED:
            return S402.QUICK_STOP_ACTIVE                       # 11
        if state in (S402.READY_TO_SWITCH_ON, S402.SWITCHED_ON):
            return S402.SWITCH_ON_DISABLED                      # 7, 10
        return state
    if not controlword & 0x01:                                  # shutdown x110
        if state in (S402.SWITCH_ON_DISABLED, S402.SWITCHED_ON, S402.OPERATION_ENABLED):
            return S402.READY_TO_SWITCH_ON                      # 2, 6, 8
        return state
    if controlword & 0x08:                                      # enable operation x1111
        if state in (S402.READY_TO_SWITCH_ON, S402.SWITCHED_ON, S402.QUICK_STOP_ACTIVE):
            return S402.OPERATION_ENABLED                       # 3+4, 4, 16
        return state
    # switch on / disable operation 0111
    if state in (S402.READY_TO_SWITCH_ON, S402.OPERATION_ENABLED):
        return S402.SWITCHED_ON                                 # 3, 5
    return state
