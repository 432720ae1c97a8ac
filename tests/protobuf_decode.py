"""A small protobuf decoder driven by the schema stored in an MCAP file (a ``FileDescriptorSet``).

The tests read Foxglove-native channels back with the schema the file carries, not with the
library that wrote them: this decoder knows only the protobuf wire format and the field numbers of
``descriptor.proto`` (no ``google.protobuf`` package is installed). Decoded messages are dicts of
field name -> value; repeated fields are lists; absent fields take proto3 defaults (0, "", [],
None for a message).
"""
from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Any

_VARINT, _I64, _LEN, _I32 = 0, 1, 2, 5
_T_DOUBLE, _T_FLOAT, _T_INT64, _T_UINT64, _T_INT32, _T_FIXED64, _T_FIXED32, _T_BOOL, _T_STRING = range(1, 10)
_T_MESSAGE, _T_BYTES, _T_UINT32, _T_ENUM, _T_SFIXED32, _T_SFIXED64, _T_SINT32, _T_SINT64 = range(11, 19)
_REPEATED = 3


def _varint(buf: bytes, i: int) -> tuple[int, int]:
    out = shift = 0
    while True:
        b = buf[i]
        i += 1
        out |= (b & 0x7F) << shift
        if not b & 0x80:
            return out, i
        shift += 7


def _fields(buf: bytes) -> list[tuple[int, int, Any]]:
    """(field number, wire type, raw value) of every field record of ``buf``."""
    out, i = [], 0
    while i < len(buf):
        tag, i = _varint(buf, i)
        num, wt = tag >> 3, tag & 7
        if wt == _VARINT:
            v, i = _varint(buf, i)
        elif wt == _I64:
            v, i = buf[i:i + 8], i + 8
        elif wt == _I32:
            v, i = buf[i:i + 4], i + 4
        elif wt == _LEN:
            n, i = _varint(buf, i)
            v, i = buf[i:i + n], i + n
        else:
            raise ValueError(f"unsupported wire type {wt}")
        out.append((num, wt, v))
    return out


@dataclass
class _Field:
    name: str
    number: int
    repeated: bool
    type: int
    type_name: str


def _str(fields: list[tuple[int, int, Any]], num: int) -> str:
    return next((v.decode() for n, _, v in fields if n == num), "")


def _descriptors(fds: bytes) -> dict[str, dict[int, _Field]]:
    """Full message name (``foxglove.SceneUpdate``) -> field number -> field, of a FileDescriptorSet."""
    messages: dict[str, dict[int, _Field]] = {}

    def message(buf: bytes, prefix: str) -> None:
        f = _fields(buf)
        name = f"{prefix}.{_str(f, 1)}" if prefix else _str(f, 1)
        table = messages.setdefault(name, {})
        for n, _, v in f:
            if n == 2:                              # FieldDescriptorProto
                ff = _fields(v)
                ints = {k: val for k, wt, val in ff if wt == _VARINT}
                table[ints[3]] = _Field(_str(ff, 1), ints[3], ints.get(4) == _REPEATED, ints[5],
                                        _str(ff, 6).lstrip("."))
            elif n == 3:                            # nested DescriptorProto
                message(v, name)

    for n, _, file in _fields(fds):
        if n != 1:
            continue
        ff = _fields(file)
        package = _str(ff, 2)
        for m, _, v in ff:
            if m == 4:
                message(v, package)
    return messages


def _scalar(ftype: int, wt: int, raw: Any) -> Any:
    if ftype == _T_DOUBLE:
        return struct.unpack("<d", raw)[0]
    if ftype == _T_FLOAT:
        return struct.unpack("<f", raw)[0]
    if ftype in (_T_FIXED64, _T_SFIXED64):
        return struct.unpack("<Q" if ftype == _T_FIXED64 else "<q", raw)[0]
    if ftype in (_T_FIXED32, _T_SFIXED32):
        return struct.unpack("<I" if ftype == _T_FIXED32 else "<i", raw)[0]
    if ftype == _T_BOOL:
        return bool(raw)
    if ftype in (_T_SINT32, _T_SINT64):
        return (raw >> 1) ^ -(raw & 1)
    if ftype in (_T_INT32, _T_INT64):
        return raw - (1 << 64) if raw >= 1 << 63 else raw
    return raw                                      # uint32, uint64, enum


def _packed(ftype: int, buf: bytes) -> list[Any]:
    if ftype in (_T_DOUBLE, _T_FIXED64, _T_SFIXED64):
        return [_scalar(ftype, _I64, buf[i:i + 8]) for i in range(0, len(buf), 8)]
    if ftype in (_T_FLOAT, _T_FIXED32, _T_SFIXED32):
        return [_scalar(ftype, _I32, buf[i:i + 4]) for i in range(0, len(buf), 4)]
    out, i = [], 0
    while i < len(buf):
        v, i = _varint(buf, i)
        out.append(_scalar(ftype, _VARINT, v))
    return out


class Decoder:
    """Decodes messages of the types a ``FileDescriptorSet`` (an MCAP ``protobuf`` schema's data) defines."""

    def __init__(self, descriptor_set: bytes) -> None:
        self.types = _descriptors(descriptor_set)

    def decode(self, type_name: str, buf: bytes) -> dict[str, Any]:
        table = self.types[type_name]
        out: dict[str, Any] = {}
        for f in table.values():                    # proto3 defaults
            out[f.name] = [] if f.repeated else (None if f.type == _T_MESSAGE else
                                                 "" if f.type == _T_STRING else b"" if f.type == _T_BYTES else 0)
        for num, wt, raw in _fields(buf):
            f = table.get(num)
            if f is None:
                continue
            if f.type == _T_MESSAGE:
                value: Any = self.decode(f.type_name, raw)
            elif f.type == _T_STRING:
                value = raw.decode()
            elif f.type == _T_BYTES:
                value = raw
            elif wt == _LEN:                        # packed repeated scalars
                out[f.name].extend(_packed(f.type, raw))
                continue
            else:
                value = _scalar(f.type, wt, raw)
            if f.repeated:
                out[f.name].append(value)
            else:
                out[f.name] = value
        return out
