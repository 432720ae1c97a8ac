"""``rtctrl stats FILE``: deadline statistics and tracking metrics of a recording.

Everything is recomputed from the ``/rtctrl/cycle`` messages
(:func:`rtctrl.loop.stats.deadline_stats` with the recorder's histogram);
the close-time statistics stored in the file are compared against them. The tracking
metrics are :func:`rtctrl.metrics.tracking_metrics` with the period and disturbance
window of the recording's configuration (:func:`rtctrl.recording.analysis.tracking_params`).
"""
from __future__ import annotations

import argparse
import json
import math
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from rtctrl.config import Config
    from rtctrl.recording import Recording


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("file", metavar="FILE", help="the MCAP recording")
    p.add_argument("--json", action="store_true", help="print the statistics as one JSON document")


def _us(x: float | None) -> str:
    return f"{'n/a':>10}" if x is None else f"{x * 1e6:10.1f}"


def format_stats(s: dict[str, Any]) -> str:
    """Human-readable report of :func:`rtctrl.recording.recording_stats`."""
    d, tr = s["deadline"], s["tracking"]
    lines = [
        f"file      {s['file']}",
        "messages  " + ", ".join(f"{k} {v}" for k, v in s["messages"].items()),
        f"cycles    {d['cycles']} (index {s['first_cycle']} .. {s['last_cycle']}, {s['duration']:.3f} s)",
        f"misses    {d['misses']} (rate {d['miss_rate']:.3g}, max consecutive {d['max_consecutive_misses']}), "
        f"skipped deadlines {d['skipped']}",
        "",
        "timing [us]       p50        p90        p99      p99.9        max       mean",
        "lateness   " + "".join(_us(d[f"lateness_{k}"]) + " " for k in ("p50", "p90", "p99", "p999", "max"))
        + _us(d["lateness_mean"]),
        "compute    " + _us(d["compute_p50"]) + " " + " " * 11 + _us(d["compute_p99"]) + " " + " " * 11
        + _us(d["compute_max"]),
        "read-write " + _us(d["total_p50"]) + " " + " " * 11 + _us(d["total_p99"]) + " " + " " * 11
        + _us(d["total_max"]),
    ]
    lines += ["", *_histogram_lines(d["histogram"])]
    lines += ["", *_tracking_lines(tr), ""]
    stored = s["stored"]
    if stored is None:
        lines.append("close-time statistics: absent (writer did not close the file)")
    else:
        same = stored == json.loads(json.dumps(d))
        lines.append("close-time statistics: " + ("identical to the recomputed ones" if same
                                                  else "DIFFER from the recomputed ones"))
    return "\n".join(lines)


def _tracking_lines(tr: dict[str, Any]) -> list[str]:
    """The :func:`rtctrl.metrics.format_table` of the recording's tracking metrics, with where
    the period and disturbance window came from."""
    from rtctrl.metrics import format_table

    window = "none" if tr["window"] is None else f"[{tr['window'][0]:g}, {tr['window'][1]:g}) s"
    source = ("  (period and window from the recording's rtctrl.config)" if not tr["defaults"] else
              "  (DEFAULTS for " + ", ".join(tr["defaults"]) + ": absent in the recording's rtctrl.config)")
    out = [f"tracking of the measured error y - r: period {tr['period'] * 1e3:g} ms, disturbance window {window}",
           source]
    if tr["metrics"] is None:
        return out + ["  no cycles"]
    return out + format_table({k: math.nan if v is None else v for k, v in tr["metrics"].items()})


def _histogram_lines(h: dict[str, Any], rows: int = 20) -> list[str]:
    """The lateness histogram, consecutive bins merged so that at most ``rows`` rows cover the occupied range."""
    counts, w = h["counts"], h["bin_width"]
    nz = [i for i, c in enumerate(counts) if c]
    out = [f"lateness histogram (bins of {w * 1e6:g} us, merged to at most {rows} rows):"]
    if nz:
        merge = -(-(nz[-1] + 1 - nz[0]) // rows)  # ceil
        groups = [(lo, sum(counts[lo:lo + merge])) for lo in range(nz[0], nz[-1] + 1, merge)]
        top = max(c for _, c in groups)
        for lo, c in groups:
            bar = "#" * max(1, round(40 * c / top)) if c else ""
            out.append(f"  {lo * w * 1e6:9.1f} .. {(lo + merge) * w * 1e6:9.1f} us {c:9d} {bar}")
    out.append(f"  >= {len(counts) * w * 1e6:g} us (overflow) {h['overflow']}")
    return out


def read_recording_with_progress(path: str) -> Recording:
    """:func:`rtctrl.recording.read_recording` of ``path`` with a progress bar on stderr, drawn on a
    terminal once the read has taken 1 s (an hour at 500 Hz takes about 100 s here; `stats` and
    `plot`)."""
    from rtctrl.progress import ProgressBar
    from rtctrl.recording import read_recording

    with ProgressBar(0, desc="reading", unit="msg", delay=1.0) as bar:
        return read_recording(path, progress=bar.to)


def run(args: argparse.Namespace, cfg: Config) -> int:
    """Print the statistics of ``args.file``; a parameter the recording lacks takes the built-in default
    (never ``cfg``'s: the report describes the recorded run)."""
    from rtctrl.config import Config
    from rtctrl.recording import recording_stats
    from rtctrl.recording.codec import json_safe

    s = recording_stats(read_recording_with_progress(args.file), Config().to_dict())
    if args.json:
        print(json.dumps(json_safe(s), indent=1, allow_nan=False))   # valid JSON: a NaN statistic is null
    else:
        print(format_stats(s))
    return 0
