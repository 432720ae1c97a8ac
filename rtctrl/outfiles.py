"""Output files written whole or not at all, and their errors as one line (a ground-floor module).

A command that replaces a file in place (``open(path, "w")``) truncates it first: a full disk, a
file-size limit or Ctrl-C then leaves neither the old file nor a complete new one.
:func:`replace_atomically` writes a temporary file beside the target and renames it over the target
only once it is complete (``os.replace``: atomic on POSIX within one file system).
"""
from __future__ import annotations

import csv
import io
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any, Callable, Iterable, Sequence

from rtctrl.errors import OutputError


def replace_atomically(path: str | Path, write: Callable[[IO[bytes]], Any]) -> Path:
    """``write(f)`` into a temporary file in ``path``'s folder, then rename it to ``path``; on any error
    the temporary file is removed, ``path`` is left as it was and the error propagates. Returns ``path``."""
    target = Path(path)
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return target


def write_text(path: str | Path, text: str) -> Path:
    """``text`` (UTF-8) into ``path``, whole or not at all."""
    data = text.encode()
    return replace_atomically(path, lambda f: f.write(data))


def write_csv(path: str | Path, header: Sequence[Any], rows: Iterable[Sequence[Any]]) -> Path:
    """A CSV file of ``header`` and ``rows`` (the csv module's dialect), whole or not at all."""
    buf = io.StringIO(newline="")
    w = csv.writer(buf)
    w.writerow(header)
    w.writerows(rows)
    return write_text(path, buf.getvalue())


def save_figure(fig: Any, path: str | Path, **savefig: Any) -> Path:
    """A matplotlib figure into ``path`` in the format its suffix names (png, svg, pdf ...), whole or
    not at all: a failed write keeps the previous image."""
    fmt = Path(path).suffix.lstrip(".").lower() or "png"
    return replace_atomically(path, lambda f: fig.savefig(f, format=fmt, **savefig))


@contextmanager
def output_errors(where: str | Path) -> Iterator[None]:
    """An :class:`OSError` of the block (writing a command's outputs into ``where``) as one
    :class:`~rtctrl.errors.OutputError` line naming the file: a full disk or a read-only folder is no traceback."""
    try:
        yield
    except OSError as exc:
        what = exc.filename if exc.filename else f"into {where}"
        raise OutputError(f"cannot write {what}: {exc.strerror or exc}") from None
