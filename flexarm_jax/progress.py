"""Progress display of long batched evaluations: a text bar with rate and ETA on stderr."""

from __future__ import annotations

import math
import sys
import time


class Progress:
    """A text progress bar with rate and ETA on a stream (stderr by default).

    On a terminal the bar is redrawn in place; otherwise a line is printed at most every
    ``log_interval`` seconds. The ETA uses the rate after the first update (which usually
    includes compilation).
    """

    def __init__(
        self, total: int, *, stream=None, label="sweep", min_interval=0.2, log_interval=10.0
    ):
        self.total = int(total)
        self.stream = sys.stderr if stream is None else stream
        self.label = label
        self.min_interval = min_interval
        self.log_interval = log_interval
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.t0 = time.perf_counter()
        self._first = None  # (time, done) at the first update
        self._last_print = -math.inf
        self.done = 0

    def _rate_eta(self, now):
        if self._first is None or self.done <= self._first[1] or now <= self._first[0]:
            return None, None
        rate = (self.done - self._first[1]) / (now - self._first[0])
        return rate, (self.total - self.done) / rate if rate > 0 else None

    def format(self, now=None) -> str:
        now = time.perf_counter() if now is None else now
        frac = self.done / self.total if self.total else 1.0
        width = 24
        filled = round(frac * width)
        rate, eta = self._rate_eta(now)
        if rate is None and self.done >= self.total and now > self.t0:
            rate, eta = self.done / (now - self.t0), 0.0  # finished in one step: overall rate
        rate_s = f"{rate:,.0f} runs/s" if rate else "-- runs/s"
        eta_s = _hms(eta) if eta is not None else "--:--:--"
        return (
            f"{self.label} [{'#' * filled}{'.' * (width - filled)}] {100 * frac:5.1f}% "
            f"{self.done}/{self.total} runs  {rate_s}  ETA {eta_s}  elapsed {_hms(now - self.t0)}"
        )

    def update(self, done: int):
        now = time.perf_counter()
        self.done = int(done)
        if self._first is None:
            self._first = (now, self.done)
        interval = self.min_interval if self.tty else self.log_interval
        if self.done < self.total and now - self._last_print < interval:
            return
        self._last_print = now
        if self.tty:
            self.stream.write("\r" + self.format(now))
        else:
            self.stream.write(self.format(now) + "\n")
        self.stream.flush()

    def close(self):
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


def _hms(seconds) -> str:
    seconds = max(0, round(seconds))
    return f"{seconds // 3600}:{seconds // 60 % 60:02d}:{seconds % 60:02d}"


def make_progress(progress, total, label="sweep"):
    if progress is None or progress is False:
        return None
    if progress is True:
        return Progress(total, label=label)
    if callable(progress) and not hasattr(progress, "update"):
        return _CallbackProgress(progress, total)
    return progress


class _CallbackProgress:
    def __init__(self, fn, total):
        self.fn, self.total = fn, total

    def update(self, done):
        self.fn(done, self.total)

    def close(self):
        pass
