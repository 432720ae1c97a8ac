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
import stat
import sys
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any, Callable, Iterable, Sequence

from rtctrl.errors import OutputError


def replace_atomically(path: str | Path, write: Callable[[IO[bytes]], Any]) -> Path:
    """``write(f)`` into a temporary file in the folder of ``path`` (of the file it links to, for a
    symbolic link), flushed to the disk, then renamed over it; on any error the temporary file is
    removed, ``path`` is left as it was and the error propagates. The file gets the mode of the file
    it replaces, else the one ``open()`` would give (0666 less the umask). Returns ``path``."""
    target = Path(os.path.realpath(path))
    try:
        mode = target.stat().st_mode & 0o777              # its permissions (no set-id bits on a new file)
    except FileNotFoundError:
        mode = 0o666 & ~_umask()
    fd, tmp = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            write(f)
            f.flush()
            os.fchmod(f.fileno(), mode)
            os.fsync(f.fileno())                      # whole on the disk before the name points to it
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    _sync_folder(target.parent)
    return Path(path)


def _sync_folder(folder: Path) -> None:
    """Flush the folder's entry of a renamed file to the disk (best effort: some file systems refuse)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _umask() -> int:
    """The process's umask, read without changing it (``os.umask`` sets it: a race with other threads
    creating files); 0o022 where /proc does not say."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    return 0o022


def write_text(path: str | Path, text: str) -> Path:
    """``text`` (UTF-8) into ``path``, whole or not at all."""
    data = text.encode()
    return replace_atomically(path, lambda f: f.write(data))


def write_text_or_stream(path: str | Path, text: str) -> None:
    """``text`` into ``path``: a regular file (or none yet) whole or not at all (:func:`write_text`); a
    stream as it comes: this process's own standard streams and descriptors (/dev/stdout, /dev/stderr,
    /dev/fd/N: written to the descriptor, whatever it is redirected to; never reopened, which would
    truncate or replace a log file), a FIFO or a device (opened without waiting for a reader: a FIFO
    nobody reads is an error, not a hang)."""
    fd = own_descriptor(Path(path))
    if fd is not None:
        for stream in (sys.stdout, sys.stderr):
            stream.flush()
        _write_all(fd, text.encode())
        return
    target = Path(path)
    if path_kind(target) in ("missing", "file"):
        write_text(target, text)
        return
    fd = os.open(target, os.O_WRONLY | os.O_NONBLOCK)    # ENXIO: a FIFO with no reader
    try:
        os.set_blocking(fd, True)
        _write_all(fd, text.encode())
    finally:
        os.close(fd)


def path_kind(path: Path) -> str:
    """What ``path`` is to a writer: ``"missing"`` (nothing there, or below a file), ``"file"`` (a
    regular file), ``"folder"``, or ``"stream"`` (a device, a FIFO, a socket: never opened as a file,
    replaced or removed). Raises OSError when it cannot be told (a name too long, a folder that
    cannot be searched)."""
    try:
        mode = path.stat().st_mode
    except (FileNotFoundError, NotADirectoryError):
        return "missing"
    if stat.S_ISREG(mode):
        return "file"
    return "folder" if stat.S_ISDIR(mode) else "stream"


def not_a_regular_file(path: Path) -> str:
    """Why ``path`` cannot be written as a file ('' when it can: missing, or a regular file)
    (:func:`path_kind`)."""
    try:
        kind = path_kind(path)
    except OSError as exc:
        return exc.strerror or type(exc).__name__
    return {"folder": "is a folder", "stream": "is not a regular file (a device, a FIFO or a socket)"}.get(kind, "")


def own_descriptor(path: Path) -> int | None:
    """The descriptor that /dev/stdout, /dev/stderr, /dev/fd/N or /proc/self/fd/N name, else None."""
    text = str(path)
    if text in ("/dev/stdout", "/dev/stderr"):
        return 1 if text.endswith("out") else 2
    for prefix in ("/dev/fd/", "/proc/self/fd/"):
        if text.startswith(prefix) and text[len(prefix):].isdigit():
            return int(text[len(prefix):])
    return None


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]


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
