"""The one mapping between a cycle record and its JSON message.

:func:`encode_cycle` turns a :data:`~rtctrl.record.CYCLE_DTYPE` record
into the JSON bytes written to MCAP and published over zenoh; it is built once
from the dtype: the record is reinterpreted through a flat dtype (every
sub-array element its own scalar field, same offsets) so one ``item()`` call
yields all values as Python scalars, which a precompiled ``%`` template
formats (floats by ``repr``: shortest round-trip text, so decoding gives the
exact same doubles). Non-finite floats become ``null``. About 20 us per record
of realistic data, dominated by the ~45 float reprs (building the equivalent
dict and ``json.dumps`` of it: about 26 us; see benchmarks/bench_recording.py).

:func:`cycle_to_json` is the same message as a dict; :func:`records_from_json`
is the inverse (``null`` -> NaN).
"""
from __future__ import annotations

import json
from typing import Any, Sequence

import numpy as np

from rtctrl.errors import RecordingError
from rtctrl.record import CYCLE_DTYPE

_CONVERSIONS = {"f": "%r", "i": "%d", "u": "%d", "b": "%s"}


def _build(dtype: np.dtype) -> tuple[np.dtype, str, tuple[int, ...], dict[str, int]]:
    names, formats, offsets, parts = [], [], [], []
    index: dict[str, int] = {}
    for name in dtype.names:
        if "nan" in name or "inf" in name:  # would collide with the non-finite rewrite below
            raise RecordingError(f"record field name {name!r} contains 'nan' or 'inf'")
        ft, off = dtype.fields[name][:2]
        base = ft.base
        conv = _CONVERSIONS[base.kind]
        if ft.shape:
            n = int(np.prod(ft.shape))
            for j in range(n):
                names.append(f"{name}[{j}]")
                formats.append(base)
                offsets.append(off + j * base.itemsize)
            parts.append(f'"{name}":[' + ",".join([conv] * n) + "]")
        else:
            index[name] = len(names)
            names.append(name)
            formats.append(ft)
            offsets.append(off)
            parts.append(f'"{name}":{conv}')
    flat = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": dtype.itemsize})
    bools = tuple(i for i, f in enumerate(formats) if f.kind == "b")
    return flat, "{" + ",".join(parts) + "}", bools, index


#: SCALAR_INDEX: scalar field name -> its position in :func:`flat_values`.
_FLAT, _TEMPLATE, _BOOLS, SCALAR_INDEX = _build(CYCLE_DTYPE)
_JSON_BOOL = ("false", "true")


def flat_values(rec: np.void) -> tuple[Any, ...]:
    """All values of a CYCLE_DTYPE record as one flat tuple of Python scalars (sub-arrays expanded)."""
    if rec.dtype != CYCLE_DTYPE:
        raise RecordingError(f"not a CYCLE_DTYPE record: dtype {rec.dtype}")
    return rec.view(_FLAT).item()


def encode_values(values: tuple[Any, ...]) -> bytes:
    """JSON message of a record given as :func:`flat_values`; NaN/inf -> null."""
    if _BOOLS:
        values = list(values)
        for i in _BOOLS:
            values[i] = _JSON_BOOL[values[i]]
        values = tuple(values)
    text = _TEMPLATE % values
    if "nan" in text or "inf" in text:
        text = text.replace("-inf", "null").replace("inf", "null").replace("nan", "null")
    return text.encode()


def encode_cycle(rec: np.void) -> bytes:
    """JSON message (UTF-8 bytes) of one CYCLE_DTYPE record; NaN/inf -> null.

    Cheap (one C-level ``item()`` + one ``%`` format), no numpy temporaries;
    not RT-safe in the loop's sense (allocates Python objects) — it runs in
    the sidecar.
    """
    return encode_values(flat_values(rec))


def cycle_to_json(rec: np.void) -> dict[str, Any]:
    """The cycle message as a JSON-ready dict (same content as :func:`encode_cycle`)."""
    return json.loads(encode_cycle(rec))


def records_from_json(messages: Sequence[dict[str, Any]]) -> np.ndarray:
    """CYCLE_DTYPE array (shape (n,)) of decoded cycle messages, in the given order.

    ``null`` floats come back as NaN. Raises :class:`RecordingError` naming a
    missing field.
    """
    out = np.zeros(len(messages), dtype=CYCLE_DTYPE)
    if not messages:
        return out
    for name in CYCLE_DTYPE.names:
        ft = CYCLE_DTYPE.fields[name][0]
        try:
            column = [m[name] for m in messages]
        except KeyError:
            i = next(i for i, m in enumerate(messages) if name not in m)
            raise RecordingError(f"cycle message {i} has no field {name!r}") from None
        out[name] = np.array(column, dtype=np.float64 if ft.base.kind == "f" else ft.base)
    return out
