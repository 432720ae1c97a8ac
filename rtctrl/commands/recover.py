"""``rtctrl recover FILE``: turn a truncated or damaged recording into a valid MCAP file.

Prints the one-line summary, then one line per chunk, record or message left out (and per channel
rebuilt); a file that is not MCAP, holds nothing recoverable or nothing of rtctrl is one error line
(exit 1).
"""
from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from rtctrl.config import Config


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", metavar="FILE", help="the MCAP recording to recover")
    p.add_argument("--out", "-o", metavar="PATH", default=None,
                   help="where to write the recovered file (default: FILE.recovered.mcap next to FILE)")
    p.add_argument("--force", action="store_true", help="replace the output file when it exists")


def run(args: argparse.Namespace, cfg: Config) -> int:
    from rtctrl.progress import ProgressBar
    from rtctrl.recording.recover import recover

    with ProgressBar(0, desc="recovering", unit="B", unit_scale=True, delay=1.0) as bar:   # a terminal, a long file
        report = recover(args.file, args.out, compression=cfg.recording.compression, replace=args.force,
                         progress=bar.to)
    print(report.line())
    for line in report.details():  # what was left out or rebuilt, one line each
        print(line)
    return 0
