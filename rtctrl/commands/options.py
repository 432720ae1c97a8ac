"""Value types of the commands' own options (argparse ``type=``): checked when the command line is read.

A bad value is argparse's one line (``rtctrl run: error: argument --summary-json: ...``), exit 2,
before anything runs: no run that moves the robot and then cannot write where it was told to.
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Callable, TypeVar

from rtctrl.outfiles import not_a_regular_file, own_descriptor, path_kind

_N = TypeVar("_N", int, float)


def _parsed(text: str, parse: Callable[[str], _N], what: str) -> _N:
    try:
        return parse(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be {what}, got {text!r}") from None


def dpi_value(text: str) -> int:
    """A ``--dpi`` value of the figure-writing commands: an integer 10..1200."""
    value = _parsed(text, int, "an integer")
    if not 10 <= value <= 1200:
        raise argparse.ArgumentTypeError(f"must be 10..1200, got {value}")
    return value


def seconds(text: str) -> float:
    """A time span of an option: a finite number of seconds > 0, at most a year."""
    value = _parsed(text, float, "a number of seconds")
    if not 0.0 < value <= 365 * 86400.0:
        raise argparse.ArgumentTypeError(f"must be > 0 and at most a year (31536000 s), got {text!r}")
    return value


def count(text: str) -> int:
    """A count of an option: an integer >= 1."""
    value = _parsed(text, int, "an integer")
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def output_file(text: str) -> Path:
    """A file a command writes (replacing it when it exists): in a folder that exists and takes files,
    and nothing but a regular file (not a folder, a device such as /dev/full, a FIFO)."""
    path = _named(text, "file")
    problem = not_a_regular_file(path)
    if problem:
        raise argparse.ArgumentTypeError(f"{path}: {problem}; give a file name")
    return _in_a_folder(path)


def output_stream(text: str) -> Path:
    """A file a command writes (as :func:`output_file`), or a stream that takes the text as it comes
    (/dev/stdout, a FIFO, a terminal: :func:`rtctrl.outfiles.write_text_or_stream`)."""
    path = _named(text, "file")
    if own_descriptor(path) is not None:                   # /dev/stdout, /dev/fd/3 ...: whatever they lead to
        return path
    try:
        kind = path_kind(path)
    except OSError as exc:
        raise argparse.ArgumentTypeError(f"{path}: {exc.strerror or exc}; give a file name") from None
    if kind == "stream":                                   # a device, a FIFO, a socket: written as a stream
        return path
    if kind == "folder":
        raise argparse.ArgumentTypeError(f"{path}: is a folder; give a file name")
    return _in_a_folder(path)


def output_folder(text: str) -> Path:
    """A folder a command writes into (made when missing): not an existing file, and not below one."""
    path = _named(text, "folder")
    try:
        for where in (path, *path.parents):
            if where.exists():
                if not where.is_dir():
                    raise argparse.ArgumentTypeError(f"{path}: {where} is not a folder")
                break
    except OSError as exc:                            # a name too long, a folder that cannot be searched
        raise argparse.ArgumentTypeError(f"{path}: {exc.strerror or exc}") from None
    return path


def _named(text: str, what: str) -> Path:
    if not text or "\0" in text:
        raise argparse.ArgumentTypeError(f"not a {what} name: {text!r}")
    return Path(os.path.expanduser(text))


def _in_a_folder(path: Path) -> Path:
    try:
        there = path.parent.is_dir()
    except OSError as exc:
        raise argparse.ArgumentTypeError(f"{path}: {exc.strerror or exc}") from None
    if not there:
        raise argparse.ArgumentTypeError(f"{path}: the folder {path.parent} does not exist")
    if not os.access(path.parent, os.W_OK | os.X_OK):      # the file is written beside its name, then renamed
        raise argparse.ArgumentTypeError(f"{path}: the folder {path.parent} is not writable")
    return path
