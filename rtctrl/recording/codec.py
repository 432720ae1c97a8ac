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
is the inverse (``null`` -> NaN), :class:`CycleDecoder` the same for a whole recording, a block
at a time.
"""
from __future__ import annotations

import json
import math
from typing import Any, Sequence

import numpy as np

from rtctrl.errors import RecordingError
from rtctrl.record import CYCLE_DTYPE

_CONVERSIONS = {"f": "%r", "i": "%d", "u": "%d", "b": "%s"}


def _fields(dtype: np.dtype) -> list[tuple[str, np.dtype, int]]:
    """(name, field dtype, byte offset) of every field of a structured dtype, in order."""
    if dtype.names is None or dtype.fields is None:
        raise RecordingError(f"not a structured dtype: {dtype}")
    return [(name, dtype.fields[name][0], dtype.fields[name][1]) for name in dtype.names]


def _build(dtype: np.dtype) -> tuple[np.dtype, str, tuple[int, ...], dict[str, int]]:
    names: list[str] = []
    formats: list[np.dtype] = []
    offsets: list[int] = []
    parts: list[str] = []
    index: dict[str, int] = {}
    for name, ft, off in _fields(dtype):
        if "nan" in name or "inf" in name:  # would collide with the non-finite rewrite below
            raise RecordingError(f"record field name {name!r} contains 'nan' or 'inf'")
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
        as_list = list(values)
        for i in _BOOLS:
            as_list[i] = _JSON_BOOL[as_list[i]]
        values = tuple(as_list)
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


def json_safe(obj: Any) -> Any:
    """``obj`` as plain JSON values: numpy arrays and scalars as lists and numbers, every non-finite
    float (a statistic of no samples) as None, so that ``json.dumps(..., allow_nan=False)`` takes it."""
    if isinstance(obj, (np.ndarray, np.generic)):
        return json_safe(obj.tolist())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    return obj


def records_from_json(messages: Sequence[Any], *, first: int = 0,
                      absent: frozenset[str] | None = None) -> np.ndarray:
    """CYCLE_DTYPE array (shape (n,)) of decoded cycle messages, in the given order.

    ``null`` floats come back as NaN. A field that recordings made before it existed lack
    (:data:`ADDED_FIELDS`: ``seq``, ``command_age``) reads as absent from every message
    of an old recording: ``seq`` then counts the messages, ``command_age`` is 0. Raises
    :class:`RecordingError` naming the first message that is not a JSON object, lacks a
    field, or holds a value that does not fit its field (wrong type, wrong array length,
    out of range).

    For a recording converted in parts (:class:`CycleDecoder`): ``first`` is the index of
    ``messages[0]`` in the recording (errors name that index, an old recording's ``seq``
    counts from it), ``absent`` the added fields the parts before lacked (None: those these
    messages all lack); a message that has one of them is refused.
    """
    out = np.zeros(len(messages), dtype=CYCLE_DTYPE)
    if not messages:
        return out
    for i, m in enumerate(messages):
        if not isinstance(m, dict):
            raise RecordingError(f"cycle message {first + i} is not a JSON object ({type(m).__name__})")
    if absent is None:
        absent = absent_fields(messages)
    for name, ft, _off in _COLUMNS:
        if name in absent:
            late = next((i for i, m in enumerate(messages) if name in m), None)
            if late is not None:
                raise RecordingError(f"cycle message {first + late} has the field {name!r} that the "
                                     "messages before it lack")
            out[name] = first + np.arange(len(messages)) if name == "seq" else 0
            continue
        try:
            column = [m[name] for m in messages]
        except KeyError:
            i = next(i for i, m in enumerate(messages) if name not in m)
            raise RecordingError(f"cycle message {first + i} has no field {name!r}") from None
        try:
            out[name] = _column(column, ft)
        except (TypeError, ValueError, OverflowError):
            i, value = _first_bad(column, ft)
            raise RecordingError(f"cycle message {first + i}: field {name!r} = {_short(value)} does not fit "
                                 f"{_kind(ft)}") from None
    return out


def absent_fields(messages: Sequence[dict[str, Any]]) -> frozenset[str]:
    """The :data:`ADDED_FIELDS` that every one of ``messages`` lacks (an old recording's)."""
    return frozenset(name for name in ADDED_FIELDS if all(name not in m for m in messages))


class CycleDecoder:
    """Decoded cycle messages, appended in file order, to one CYCLE_DTYPE array.

    Converted :data:`BLOCK` messages at a time (:func:`records_from_json`), so reading a long
    recording holds its array (299 bytes per cycle) rather than its messages as dicts (about
    4 kB per cycle: an hour at 500 Hz was 7.6 GB). The same array as one
    :func:`records_from_json` of all the messages; of several faults it names the first block's
    (one conversion checks every message's type first, then field by field), indices counted over
    the whole recording; an old recording's missing fields are those its first block lacks.
    """

    #: messages per conversion
    BLOCK = 4096

    def __init__(self) -> None:
        self._pending: list[Any] = []
        self._blocks: list[np.ndarray] = []
        self._count = 0
        self._absent: frozenset[str] | None = None

    def append(self, message: Any) -> None:
        """Add the next cycle message (raises :class:`RecordingError` as :func:`records_from_json`)."""
        self._pending.append(message)
        if len(self._pending) >= self.BLOCK:
            self._convert()

    def array(self) -> np.ndarray:
        """Every message appended so far, as one CYCLE_DTYPE array (shape (n,))."""
        self._convert()
        if not self._blocks:
            return np.zeros(0, dtype=CYCLE_DTYPE)
        if len(self._blocks) > 1:
            self._blocks = [np.concatenate(self._blocks)]
        return self._blocks[0]

    def _convert(self) -> None:
        messages = self._pending
        if not messages:
            return
        self._blocks.append(records_from_json(messages, first=self._count, absent=self._absent))
        if self._absent is None:
            self._absent = absent_fields(messages)
        self._count += len(messages)
        self._pending = []


#: Fields added to CYCLE_DTYPE after recordings were made without them (timing issue: the
#: consecutive counter and the command age); an old recording still reads.
ADDED_FIELDS = ("seq", "command_age")

#: (name, dtype, offset) of every CYCLE_DTYPE field.
_COLUMNS = _fields(CYCLE_DTYPE)


def _column(values: list[Any], ft: np.dtype) -> np.ndarray:
    """``values`` (one per message) as an array of field type ``ft``; raises TypeError / ValueError /
    OverflowError when one does not fit (an object, a non-numeric string, a ragged or wrong-length array,
    an integer out of range, ...)."""
    arr = np.array(values, dtype=np.float64 if ft.base.kind == "f" else ft.base)
    if arr.shape[1:] != ft.shape:
        raise ValueError(f"shape {arr.shape[1:]}, expected {ft.shape}")
    return arr


def _first_bad(values: list[Any], ft: np.dtype) -> tuple[int, Any]:
    for i, v in enumerate(values):
        try:
            _column([v], ft)
        except (TypeError, ValueError, OverflowError):
            return i, v
    return 0, values[0]  # only the combination failed (cannot happen for fixed shapes)


def _kind(ft: np.dtype) -> str:
    base = {"f": "a number or null", "b": "a boolean", "i": "an integer", "u": "an integer"}[ft.base.kind]
    return f"an array of {int(np.prod(ft.shape))} x {base}" if ft.shape else base


def _short(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."
