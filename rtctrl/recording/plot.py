"""Time histories of a recording as a PNG (matplotlib, Agg backend: no display needed)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from rtctrl.errors import RecordingError
from rtctrl.outfiles import save_figure
from rtctrl.recording.reader import Recording


def _period(rec: Recording) -> float:
    """The loop period (s) of the recording: its ``rtctrl.config``, else the median deadline step."""
    loop = rec.metadata.get("rtctrl.config", {}).get("loop", {})
    if isinstance(loop, dict) and isinstance(loop.get("period"), (int, float)):
        return float(loop["period"])
    steps = np.diff(rec.cycles["t_deadline"]) / np.maximum(np.diff(rec.cycles["cycle"]), 1)
    return float(np.median(steps)) if steps.size else 0.0


def plot_recording(rec: Recording, out: str | Path, *, dpi: int = 110) -> Path:
    """Draw position vs reference, tracking error, torques and loop timing over time; save as PNG.

    Time axis: ``t_deadline`` relative to the first cycle (s). Raises
    :class:`RecordingError` when the recording has no cycle messages or the
    PNG cannot be written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    c = rec.cycles
    if len(c) == 0:
        raise RecordingError(f"{rec.path}: no /rtctrl/cycle messages to plot")
    t = c["t_deadline"] - c["t_deadline"][0]
    e = (c["y"] - c["r"]) * 1e3
    fig, axes = plt.subplots(4, 1, figsize=(10, 11), sharex=True)
    ax = axes[0]
    for i, name in enumerate(("x", "y")):
        ax.plot(t, c["y"][:, i] * 1e3, lw=0.8, label=f"{name} measured")
        ax.plot(t, c["r"][:, i] * 1e3, lw=0.8, ls="--", label=f"{name} reference")
    ax.set_ylabel("position [mm]")
    ax.legend(loc="upper right", fontsize=8, ncol=2)
    ax = axes[1]
    for i, name in enumerate(("x", "y")):
        ax.plot(t, e[:, i], lw=0.8, label=f"e_{name} = y_{name} - r_{name}")
    ax.set_ylabel("tracking error [mm]")
    ax.legend(loc="upper right", fontsize=8)
    ax = axes[2]
    for j in range(c["u"].shape[1]):
        ax.plot(t, c["u"][:, j], lw=0.8, label=f"u{j + 1}")
    ax.set_ylabel("torque command [N m]")
    ax.legend(loc="upper right", fontsize=8, ncol=4)
    ax = axes[3]
    # a cycle misses when its write ends more than one period after its deadline
    done = (c["lateness"] + c["d_total"]) * 1e6
    ax.plot(t, c["lateness"] * 1e6, lw=0.6, label="wake-up lateness")
    ax.plot(t, done, lw=0.6, label="write done (lateness + read..write)")
    period = _period(rec)
    ax.axhline(period * 1e6, color="r", lw=1.0, ls="--", label=f"deadline: 1 period = {period * 1e6:.0f} µs")
    missed = np.flatnonzero(c["missed"])
    if missed.size:
        ax.plot(t[missed], done[missed], "rx", ms=4, label=f"missed ({missed.size})")
    ax.set_ylim(bottom=0.0)
    ax.set_ylabel("time after the deadline [µs]")
    ax.set_xlabel("time since first cycle [s]")
    ax.legend(loc="upper right", fontsize=8)
    for ax in axes:
        ax.grid(True, lw=0.3)
        ax.ticklabel_format(axis="y", style="plain", useOffset=False)   # values as they are: no 1e7 offset
    fig.suptitle(f"{Path(rec.path).name}: {len(c)} cycles", fontsize=10)
    fig.tight_layout()
    path = Path(out)
    try:
        save_figure(fig, path, dpi=dpi)              # PNG by its suffix; an old image stays whole
    except OSError as exc:
        raise RecordingError(f"cannot write {path}: {exc.strerror or exc}") from None
    except (ValueError, OverflowError) as exc:   # matplotlib's ticks of absurd values (a torque of 1e308)
        raise RecordingError(f"cannot draw {rec.path}: {' '.join(str(exc).split())}") from None
    finally:
        plt.close(fig)
    return path
