"""Before/after in the same run: a git revision ("before") against the work tree ("after").

Used by ``bench_loop.py --baseline REV`` and ``bench_control.py --baseline REV``:

* :func:`exported` writes REV's tree to a temporary directory (``git archive REV | tar -x``),
  removed at the end; the work tree is used as it is (uncommitted changes included);
* :func:`rounds` runs ``benchmarks/probe.py`` (the same measurement on either API) in a fresh
  interpreter per tree and round, ``PYTHONPATH`` = that tree, BLAS pinned to one thread. Both
  probes of a round are built first (imports, design, controller), then take short
  measurement steps alternately -- before, after, after, before, ... -- the idle one blocked
  on its pipe: drift and load bursts of a shared machine hit both trees alike;
* :func:`pooled`, :func:`paired`, :func:`pct`, :func:`ratio`, :func:`header`: what the tables
  print (after/before: of the pooled medians / p99, and the median of the ratios of steps
  taken back to back).

No project import here: the parent process measures nothing itself.
"""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

REPO = Path(__file__).resolve().parents[1]
PROBE = Path(__file__).resolve().parent / "probe.py"
#: every BLAS / OpenMP thread knob: one thread, as in the real-time process
BLAS_ENV = {v: "1" for v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "BLIS_NUM_THREADS",
                             "VECLIB_MAXIMUM_THREADS", "NUMEXPR_NUM_THREADS")}


def resolve(repo: Path, rev: str) -> str:
    """The full commit id of ``rev`` (raises on an unknown revision)."""
    return subprocess.run(["git", "-C", str(repo), "rev-parse", "--verify", f"{rev}^{{commit}}"],
                          check=True, capture_output=True, text=True).stdout.strip()


@contextlib.contextmanager
def exported(repo: Path, rev: str) -> Iterator[Path]:
    """The tree of ``rev`` in a temporary directory (git archive; the repository is not touched)."""
    tmp = Path(tempfile.mkdtemp(prefix=f"rtctrl-baseline-{rev[:12]}-"))
    try:
        archive = subprocess.Popen(["git", "-C", str(repo), "archive", "--format=tar", rev], stdout=subprocess.PIPE)
        subprocess.run(["tar", "-x", "-C", str(tmp)], stdin=archive.stdout, check=True)
        archive.stdout.close()
        if archive.wait() != 0:
            raise RuntimeError(f"git archive {rev} failed")
        yield tmp
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


class Probe:
    """One live ``probe.py --serve`` on ``tree``: a fresh interpreter, ``PYTHONPATH`` = ``tree``, BLAS
    pinned to one thread; :meth:`step` runs one measurement step and returns its arrays."""

    def __init__(self, tree: Path, what: str, args: list[str], tmp: Path, label: str) -> None:
        env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONSTARTUP", "PYTHONHOME")}
        env.update(BLAS_ENV, PYTHONPATH=str(tree), PYTHONDONTWRITEBYTECODE="1")
        self.tree, self.tmp, self.label, self.n = tree, tmp, label, 0
        self.err = open(tmp / f"{label}.stderr", "w+")
        cmd = [sys.executable, str(PROBE), what, "--serve", "--root", str(tree), *args]
        self.proc = subprocess.Popen(cmd, env=env, cwd=str(tree), stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=self.err, text=True, bufsize=1)

    def _reply(self) -> dict:
        line = self.proc.stdout.readline()
        rep = json.loads(line) if line else {"ok": False, "error": f"exited ({self.proc.wait()})"}
        if not rep.get("ok"):
            self.err.flush()
            self.err.seek(0)
            raise RuntimeError(f"probe on {self.tree} failed: {rep.get('error')}\n{self.err.read()[-4000:]}")
        return rep

    def ready(self) -> None:
        self._reply()

    def _ask(self, op: str, amount: float = 0.0) -> dict:
        self.n += 1
        out = self.tmp / f"{self.label}-{self.n}.npz"
        self.proc.stdin.write(json.dumps({"op": op, "amount": amount, "out": str(out)}) + "\n")
        self.proc.stdin.flush()
        self._reply()
        with np.load(out) as d:
            res = {k: d[k] for k in d.files}
        out.unlink()
        return res

    def step(self, op: str, amount: float) -> dict:
        return self._ask(op, amount)

    def quit(self) -> dict:
        meta = json.loads(str(self._ask("quit")["meta"]))
        self.proc.wait(timeout=60)
        self.err.close()
        return meta

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self.err.close()


def rounds(n: int, trees: dict[str, Path], what: str, args: list[str], steps: list[tuple[str, float]],
           report: Callable[[int, str, list[dict], dict], None] | None = None) -> dict[str, list[dict]]:
    """``n`` rounds; per round one fresh probe per tree (both built before the first step, then idle
    while the other measures) and the ``steps`` taken alternately on the trees, the order flipped
    from step to step and from round to round. Returns per tree one entry per round:
    ``{"steps": [arrays of step i], "meta": ...}``."""
    labels = list(trees)
    runs: dict[str, list[dict]] = {label: [] for label in labels}
    with tempfile.TemporaryDirectory(prefix="rtctrl-probe-") as tmp_:
        tmp = Path(tmp_)
        for r in range(n):
            probes = {label: Probe(trees[label], what, args, tmp, f"{label}{r}") for label in labels}
            try:
                for p in probes.values():
                    p.ready()
                got: dict[str, list[dict]] = {label: [] for label in labels}
                for i, (op, amount) in enumerate(steps):
                    for label in (labels if (i + r) % 2 == 0 else labels[::-1]):
                        got[label].append(probes[label].step(op, amount))
                for label in labels:
                    runs[label].append({"steps": got[label], "meta": probes[label].quit()})
            finally:
                for p in probes.values():
                    p.kill()
            if report is not None:
                for label in labels:
                    report(r, label, runs[label][-1]["steps"], runs[label][-1]["meta"])
    return runs


def pooled(runs: list[dict], key: str, skip: int = 0) -> np.ndarray:
    """One array of ``key`` over every round and step (the first ``skip`` samples of each step dropped)."""
    parts = [np.asarray(s[key], dtype=float)[skip:] for r in runs for s in r["steps"] if key in s]
    return np.concatenate(parts) if parts else np.zeros(0)


def paired(before: list[dict], after: list[dict], key: str, stat: Callable[[np.ndarray], float],
           skip: int = 0) -> np.ndarray:
    """stat(after) / stat(before) of every pair of steps taken back to back (same round, same step)."""
    out = []
    for rb, ra in zip(before, after):
        for sb, sa in zip(rb["steps"], ra["steps"]):
            if key in sb:
                b, a = stat(np.asarray(sb[key], float)[skip:]), stat(np.asarray(sa[key], float)[skip:])
                if b > 0:
                    out.append(a / b)
    return np.asarray(out)


def pct(x: np.ndarray, q: float) -> float:
    return float(np.percentile(x, q)) if len(x) else float("nan")


def ratio(after: float, before: float) -> str:
    return f"{after / before:.3f}" if before > 0 and np.isfinite(before) and np.isfinite(after) else "-"


def header(rev: str, commit: str, rounds_: int, steps: int) -> str:
    la = os.getloadavg()
    return (f"before = {rev} ({commit[:12]}, git archive), after = work tree {REPO} (uncommitted changes "
            f"included)\n{rounds_} rounds, a fresh interpreter per tree and round, {steps} steps per round "
            f"taken alternately (before/after, after/before, ...), BLAS 1 thread; {os.cpu_count()} CPUs, "
            f"load average {la[0]:.2f} {la[1]:.2f} {la[2]:.2f}")


def loadavg() -> str:
    la = os.getloadavg()
    return f"load average at the end {la[0]:.2f} {la[1]:.2f} {la[2]:.2f}"
