"""``rtctrl recover FILE``: turn a truncated recording (writer killed) into a valid MCAP file."""
from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from rtctrl.config import Config


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", metavar="FILE", help="the MCAP recording to recover")
    p.add_argument("--out", "-o", metavar="PATH", default=None,
                   help="where to write the recovered file (default: FILE.recovered.mcap next to FILE)")


def run(args: argparse.Namespace, cfg: Config) -> int:
    from rtctrl.recording.recover import recover

    report = recover(args.file, args.out, compression=cfg.recording.compression)
    print(report.line())
    return 0
