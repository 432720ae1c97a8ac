"""Where recordings go, how rotated files are named, and which old ones retention deletes.

**Folder.** :func:`resolve_folder`: ``recording.folder`` absolute (``~`` expanded) as it is; relative
inside :func:`state_directory`: ``$STATE_DIRECTORY`` (set by systemd for ``StateDirectory=``; its first
entry when it lists several), else ``$XDG_STATE_HOME/rtctrl`` (when absolute, as the XDG base directory
specification requires), else ``~/.local/state/rtctrl``. Never the working directory.

**Names.** A run's first file is ``recording.file_pattern`` of its start time (or ``--record FILE``); a
sidecar restart continues in ``<stem>-2.mcap``, ``-3`` ... (:mod:`rtctrl.telemetry.sidecar`); rotation
continues a file ``<stem>.mcap`` in ``<stem>_000001.mcap``, ``<stem>_000002.mcap`` ...
(:func:`segment_path`; six digits: the names of one part sort in time, ``_`` sorts after ``.``).

**Retention** (:func:`apply_retention`), run whenever a file starts: the recordings of the folder —
files whose name matches ``file_pattern`` (its ``%`` fields as digits) or the running file's family,
each with the restart and rotation suffixes (:func:`family_regex`) — oldest first by modification
time (a finished file's is its close time), are deleted while there are more than ``keep_files``
(the new file included) or the finished ones total more than ``keep_bytes``. The files being
written (``protect``) are never deleted; nothing but regular files of those names is touched (a
``--record /tmp/x.mcap`` run may delete older ``x*.mcap`` parts and timestamped recordings of ``/tmp``,
nothing else).
"""
from __future__ import annotations

import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Mapping

#: digits of the rotation suffix ``_NNNNNN``
SEGMENT_DIGITS = 6
#: the state directory's name below XDG_STATE_HOME / ~/.local/state
APP = "rtctrl"
#: strftime fields -> the regex of what they print (others: any run of characters without a slash)
_FIELDS = {"Y": r"\d{4}", "m": r"\d{2}", "d": r"\d{2}", "H": r"\d{2}", "M": r"\d{2}", "S": r"\d{2}",
           "y": r"\d{2}", "j": r"\d{3}", "s": r"\d+", "%": "%"}
#: restart suffix -N (or -N.M) and rotation suffix _NNNNNN, each optional, before .mcap
_SUFFIXES = r"(?:-\d+(?:\.\d+)?)?(?:_\d{%d}(?:\.\d+)?)?\.mcap" % SEGMENT_DIGITS


def state_directory(env: Mapping[str, str] | None = None) -> Path:
    """The state directory of rtctrl (see the module docstring); ``env`` defaults to ``os.environ``."""
    env = os.environ if env is None else env
    systemd = env.get("STATE_DIRECTORY", "").split(":")[0]
    if systemd and os.path.isabs(systemd):
        return Path(systemd)
    xdg = env.get("XDG_STATE_HOME", "")
    if xdg and os.path.isabs(xdg):
        return Path(xdg) / APP
    home = env.get("HOME") or os.path.expanduser("~")
    return Path(home) / ".local" / "state" / APP


def resolve_folder(folder: str | Path, env: Mapping[str, str] | None = None) -> Path:
    """``recording.folder`` as an absolute path: absolute (``~`` expanded) as it is, relative inside
    :func:`state_directory`."""
    path = Path(os.path.expanduser(str(folder)))
    return path if path.is_absolute() else state_directory(env) / path


def free_sibling(first: Path, tag: str) -> Path:
    """``<stem><tag><suffix>`` beside ``first``, or ``<stem><tag>.<n><suffix>`` with the first
    ``n`` that names no existing file."""
    path = first.with_name(f"{first.stem}{tag}{first.suffix}")
    n = 1
    while path.exists():
        path = first.with_name(f"{first.stem}{tag}.{n}{first.suffix}")
        n += 1
    return path


def segment_path(first: Path, index: int) -> Path:
    """The file rotation number ``index`` (>= 1) of a part whose first file is ``first``:
    ``<stem>_<index:06d>.mcap`` beside it (``.<n>`` before the suffix if that name is taken)."""
    return free_sibling(first, f"_{index:0{SEGMENT_DIGITS}d}")


def pattern_regex(file_pattern: str) -> str:
    """The regex of the names ``time.strftime(file_pattern)`` gives, without the final ``.mcap``."""
    stem = file_pattern[: -len(".mcap")] if file_pattern.endswith(".mcap") else file_pattern
    out, i = [], 0
    while i < len(stem):
        c = stem[i]
        if c == "%" and i + 1 < len(stem):
            out.append(_FIELDS.get(stem[i + 1], r"[^/]+?"))
            i += 2
        else:
            out.append(re.escape(c))
            i += 1
    return "".join(out)


def family_regex(file_pattern: str, first: Path | None = None) -> re.Pattern[str]:
    """Names retention may delete: ``file_pattern``'s, and ``first``'s stem, each with the restart and
    rotation suffixes (``-N``, ``-N.M``, ``_NNNNNN``, ``_NNNNNN.M``) and ``.mcap``."""
    stems = [pattern_regex(file_pattern)]
    if first is not None:
        stem = first.name[: -len(".mcap")] if first.name.endswith(".mcap") else first.stem
        stems.append(re.escape(stem))
    return re.compile("(?:" + "|".join(stems) + ")" + _SUFFIXES)


@dataclass
class Retention:
    """What one :func:`apply_retention` did: files deleted (with their sizes), errors (path: reason), and
    the recordings kept (count, bytes)."""

    deleted: list[tuple[str, int]] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    kept_files: int = 0
    kept_bytes: int = 0

    def as_dict(self) -> dict[str, object]:
        return {"deleted": [{"file": f, "bytes": b} for f, b in self.deleted], "errors": list(self.errors),
                "kept_files": self.kept_files, "kept_bytes": self.kept_bytes}


def apply_retention(folder: Path, names: re.Pattern[str], *, keep_files: int, keep_bytes: int,
                    protect: Iterable[Path] = ()) -> Retention:
    """Delete the oldest recordings of ``folder`` (names matching ``names``) beyond ``keep_files`` files
    (0 = no limit; the protected files count) or ``keep_bytes`` bytes of unprotected files (0 = no limit).
    Oldest = smallest modification time, then name. ``protect``: files being written, never deleted.
    Errors (a file that cannot be deleted) are collected, never raised."""
    out = Retention()
    protected = {p.resolve() for p in protect}
    try:
        entries = list(os.scandir(folder))
    except OSError as exc:
        out.errors.append(f"{folder}: {exc.strerror or exc}")
        return out
    files: list[tuple[float, str, Path, int]] = []
    n_protected = 0
    for entry in entries:
        if not names.fullmatch(entry.name):
            continue
        try:
            if not entry.is_file(follow_symlinks=False):
                continue
            st = entry.stat(follow_symlinks=False)
        except OSError:
            continue                          # vanished meanwhile
        path = Path(entry.path)
        if path.resolve() in protected:
            n_protected += 1
            continue
        files.append((st.st_mtime, entry.name, path, st.st_size))
    files.sort()
    total = sum(f[3] for f in files)
    count = len(files) + n_protected
    for _, _, path, size in files:
        over_count = keep_files > 0 and count > keep_files
        over_bytes = keep_bytes > 0 and total > keep_bytes
        if not (over_count or over_bytes):
            break
        try:
            path.unlink()
        except FileNotFoundError:
            pass
        except OSError as exc:
            out.errors.append(f"{path}: {exc.strerror or exc}")
            continue
        else:
            out.deleted.append((str(path), size))
        count -= 1
        total -= size
    out.kept_files, out.kept_bytes = count, total
    return out
