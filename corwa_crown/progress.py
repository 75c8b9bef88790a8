"""Progress display: a tqdm bar on a terminal, a plain line every few seconds elsewhere.

tqdm redraws its bar with carriage returns, which fills a log file (``corwa batch
... > log 2>&1``) with one overwritten line per update.  ``progress_bar`` looks at
the stream the bar would write to: a terminal gets tqdm, anything else gets
:class:`LineProgress`, which writes whole lines (``\\n`` only), at most one per
``every_s`` seconds and one when it closes.

    bar = progress_bar(total=len(todo), desc="instances", unit="inst")
    for row in rows:
        bar.update(1)
        bar.set_postfix_str(row["result"])
    bar.close()

It depends on nothing of corwa_crown, so any package may use it.
"""
from __future__ import annotations

import sys
import time
from typing import IO, Iterable, Iterator, Optional

DEFAULT_EVERY_S = 5.0


def _is_terminal(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False


class LineProgress:
    """The subset of tqdm's interface that corwa_crown uses, printing whole lines.

    n: progress so far (settable, as with tqdm); total: its end (None: unknown).
    A line is written on update/refresh when ``every_s`` seconds have passed since
    the last one, and on close when ``leave`` is true.
    """

    def __init__(self, iterable: Optional[Iterable] = None, total: Optional[float] = None,
                 desc: str = "", unit: str = "it", file: Optional[IO[str]] = None,
                 leave: bool = True, every_s: float = DEFAULT_EVERY_S):
        self.iterable = iterable
        if total is None and iterable is not None and hasattr(iterable, "__len__"):
            total = len(iterable)
        self.total, self.desc, self.unit = total, desc, unit
        self.file = file if file is not None else sys.stderr
        self.leave, self.every_s = leave, float(every_s)
        self.n = 0
        self.postfix = ""
        self._t0 = time.monotonic()
        self._last = self._t0
        self._closed = False

    def __iter__(self) -> Iterator:
        for item in self.iterable or ():
            yield item
            self.update(1)
        self.close()

    def __enter__(self) -> "LineProgress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def update(self, n: float = 1) -> None:
        self.n += n
        self._maybe_write()

    def set_postfix_str(self, s: str = "", refresh: bool = True) -> None:
        self.postfix = str(s)
        if refresh:
            self._maybe_write()

    def refresh(self) -> None:
        self._maybe_write()

    def line(self) -> str:
        """The text of one progress line (no line end)."""
        if self.total:
            done = f"{self.n:g}/{self.total:g}{' ' + self.unit if self.unit else ''} ({100.0 * self.n / self.total:.1f}%)"
        else:
            done = f"{self.n:g}{' ' + self.unit if self.unit else ''}"
        text = f"{self.desc}: {done}, {time.monotonic() - self._t0:.0f} s"
        return f"{text}, {self.postfix}" if self.postfix else text

    def _write(self) -> None:
        self.file.write(self.line() + "\n")
        self.file.flush()
        self._last = time.monotonic()

    def _maybe_write(self) -> None:
        if not self._closed and time.monotonic() - self._last >= self.every_s:
            self._write()

    def close(self) -> None:
        if not self._closed:
            if self.leave:
                self._write()
            self._closed = True


class _Off(LineProgress):
    """A disabled bar: counts, writes nothing."""

    def _write(self) -> None:
        pass


def progress_bar(iterable: Optional[Iterable] = None, total: Optional[float] = None, desc: str = "",
                 unit: str = "it", disable: bool = False, file: Optional[IO[str]] = None,
                 leave: bool = True, every_s: float = DEFAULT_EVERY_S, **tqdm_kwargs):
    """A tqdm bar when ``file`` (default stderr) is a terminal, else a :class:`LineProgress`.

    ``tqdm_kwargs`` (e.g. bar_format) only reach tqdm.  ``disable``: nothing is written.
    """
    stream = file if file is not None else sys.stderr
    if disable:
        return _Off(iterable, total, desc, unit, stream, leave, every_s)
    if _is_terminal(stream):
        from tqdm import tqdm
        return tqdm(iterable, total=total, desc=desc, unit=unit, file=stream, leave=leave, **tqdm_kwargs)
    return LineProgress(iterable, total, desc, unit, stream, leave, every_s)
