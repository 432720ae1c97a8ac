"""Progress bars of the long offline work (``compare``, ``study``, reading a recording): tqdm on a
stream (stderr), drawn only where someone watches it: a terminal. A redirected stderr (a log file,
CI, a pipe) gets no redraws. tqdm is imported on first use. Not RT.
"""
from __future__ import annotations

import sys
from typing import Self, TextIO


def is_terminal(stream: TextIO) -> bool:
    """Whether ``stream`` is a terminal (False for a closed stream or one without ``isatty``)."""
    isatty = getattr(stream, "isatty", None)
    try:
        return bool(isatty is not None and isatty())
    except ValueError:                    # a closed stream
        return False


class ProgressBar:
    """A bar over ``total`` ``unit``s named ``desc`` on ``stream`` (default stderr).

    ``show`` None = only on a terminal; ``delay`` s: drawn only once the work has taken that long
    (a quick job leaves no line); ``unit_scale``: k, M, G prefixes (bytes). ``total`` 0 = not known
    yet (:meth:`to` may give it). A context manager: closed however the work ends.
    """

    def __init__(self, total: int, stream: TextIO | None = None, *, desc: str, unit: str,
                 show: bool | None = None, delay: float = 0.0, unit_scale: bool = False) -> None:
        from tqdm import tqdm

        self.stream = sys.stderr if stream is None else stream
        self._bar = tqdm(total=max(0, int(total)) or None, file=self.stream, unit=unit, desc=desc,
                         dynamic_ncols=True, leave=True, delay=delay, unit_scale=unit_scale,
                         disable=not (is_terminal(self.stream) if show is None else show))

    @property
    def n(self) -> int:
        """The position (units done)."""
        return int(self._bar.n)

    def to(self, n: int, total: int | None = None) -> None:
        """Move to ``n`` units done (never back), and to ``total`` when given and > 0."""
        if total and total != self._bar.total:
            self._bar.total = total
        if self._bar.total:
            n = min(n, int(self._bar.total))
        if n > self._bar.n:
            self._bar.update(n - self._bar.n)

    def update(self, n: int = 1) -> None:
        """``n`` more units done."""
        self.to(self.n + n)

    def label(self, text: str) -> None:
        """Show ``text`` next to the bar (the current item)."""
        self._bar.set_postfix_str(text, refresh=True)

    def close(self) -> None:
        """End the bar (its last state stays on the terminal)."""
        self._bar.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
