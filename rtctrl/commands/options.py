"""Value types of the commands' own options (argparse ``type=``): checked when the command line is read.

A bad value is argparse's one line (``rtctrl run: error: argument --summary-json: ...``), exit 2,
before anything runs: no run that moves the robot and then cannot write where it was told to.
"""
from __future__ import annotations

import argparse
import os
from pathlib import Path
from typing import Callable, TypeVar

from rtctrl.recording.rotation import not_a_regular_file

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
    """A file a command writes (replacing it when it exists): its folder must exist, and the path must
    not be anything but a regular file (a folder, a device such as /dev/full, a FIFO)."""
    path = Path(os.path.expanduser(text))
    if not text or "\0" in text:
        raise argparse.ArgumentTypeError(f"not a file name: {text!r}")
    problem = not_a_regular_file(path)
    if problem:
        raise argparse.ArgumentTypeError(f"{path}: {problem}; give a file name")
    if not path.parent.is_dir():
        raise argparse.ArgumentTypeError(f"{path}: the folder {path.parent} does not exist")
    return path


def output_folder(text: str) -> Path:
    """A folder a command writes into (made when missing): not an existing file, and not below one."""
    path = Path(os.path.expanduser(text))
    if not text or "\0" in text:
        raise argparse.ArgumentTypeError(f"not a folder name: {text!r}")
    for where in (path, *path.parents):
        if where.exists():
            if not where.is_dir():
                raise argparse.ArgumentTypeError(f"{path}: {where} is not a folder")
            break
    return path
