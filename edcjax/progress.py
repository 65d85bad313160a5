"""Progress of the long jobs on stderr: a tqdm bar on a terminal, timestamped lines in a log.

On a terminal (stderr is a TTY) each loop shows a tqdm bar; an inner loop's bar sits below
its parent's and is removed when it ends. Where stderr is not a terminal (a CI log,
``nohup``, a pipe) tqdm with ``disable=None`` draws nothing, which left the main job silent
for minutes on a loaded machine; there every loop writes plain lines instead, stamped with
the time since the run started::

    [   0.0 s] paper: section 1/6 linear ...
    [  40.2 s] paper: section 1/6 linear done in 40.2 s
    [  52.9 s]   delay sweep 388 rad/s: 4/10 delays (40 %), 3.1 s/delay, ~19 s left

A loop opened with ``log_each=True`` (the paper's sections: few and long) logs the start
and end of every item. Any other loop logs its start, then at most one line per
``min_interval_s`` and its last item, so a log stays short. ``edcjax ... --quiet``
(:func:`configure` with ``quiet=True``) silences both forms.

Hook-ups are one line in a job's loop: ``for tau in track(taus, "delay sweep", unit="delay"):``,
or :class:`Progress` with :meth:`Progress.update` where the work comes in counted pieces
(Monte Carlo chunks of many scenarios).
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable, Iterable, Iterator
from typing import Any, TextIO, TypeVar

__all__ = ["DEFAULT_MIN_INTERVAL_S", "Progress", "configure", "track"]

T = TypeVar("T")

DEFAULT_MIN_INTERVAL_S = 10.0
"""Shortest time between two throttled log lines [s]: a 10-minute job writes about 60."""

_settings: dict[str, Any] = {
    "quiet": False,
    "stream": None,  # None: sys.stderr at the time of writing (so redirections apply)
    "tty": None,  # None: ask the stream
    "min_interval_s": DEFAULT_MIN_INTERVAL_S,
    "clock": time.monotonic,
}
_t0: float | None = None
_open: list[Progress] = []


def configure(**settings: Any) -> dict[str, Any]:
    """Set how progress is shown and restart the clock of the timestamps; return the old settings.

    Keys: ``quiet`` (show nothing), ``stream`` (default: ``sys.stderr``), ``tty`` (force the
    bar, True, or the log lines, False; default: ``stream.isatty()``), ``min_interval_s``
    (throttle of the log lines) and ``clock`` (a ``time.monotonic``-like function, for tests).
    ``configure(**old)`` restores them.
    """
    global _t0
    unknown = set(settings) - set(_settings)
    if unknown:
        raise TypeError(f"unknown progress setting(s) {sorted(unknown)}; the settings are {sorted(_settings)}")
    old = dict(_settings)
    _settings.update(settings)
    _t0 = _settings["clock"]()
    _open.clear()  # a loop left open by an error of the previous run must not indent this one
    return old


def _stream() -> TextIO:
    return _settings["stream"] if _settings["stream"] is not None else sys.stderr


def _is_tty(stream: TextIO) -> bool:
    if _settings["tty"] is not None:
        return bool(_settings["tty"])
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):  # no isatty, or a closed stream
        return False


def _plural(unit: str) -> str:
    if unit.endswith("s"):
        return unit
    if unit.endswith(("x", "z", "ch", "sh")):  # batch → batches, not "batchs"
        return unit + "es"
    if unit.endswith("y") and unit[-2:-1] not in "aeiou":
        return unit[:-1] + "ies"
    return unit + "s"


def _duration(s: float) -> str:
    return f"{s:.1f} s" if s < 120 else f"{s / 60:.1f} min"


class Progress:
    """One loop's progress: a tqdm bar on a terminal, throttled log lines otherwise.

    Args:
        desc: what the loop does (``"paper"``, ``"delay sweep 388 rad/s"``).
        total: number of items (``None``: unknown).
        unit: one item (``"section"``, ``"delay"``, ``"scenario"``), singular.
        initial: items already done (a resumed sweep).
        log_each: log the start and end of every item (with :meth:`begin`), unthrottled.
        disable: show nothing (as ``quiet``, for this loop only).
        unit_scale: tqdm's ``unit_scale`` (12.3k scenarios) on the bar.
    """

    def __init__(self, desc: str, total: int | None = None, *, unit: str = "item", initial: int = 0,
                 log_each: bool = False, disable: bool = False, unit_scale: bool = False):
        global _t0
        self.desc, self.total, self.unit, self.log_each = desc, total, unit, log_each
        self.n = initial
        self._initial = initial
        self._clock = _settings["clock"]
        if _t0 is None:
            _t0 = self._clock()
        self._start = self._last_line = self._clock()
        self._item_start = self._start
        self._label: str | None = None
        self._bar = None
        self._closed = False
        self.enabled = not (disable or _settings["quiet"])
        self.depth = len(_open)
        _open.append(self)
        if not self.enabled:
            return
        stream = _stream()
        if _is_tty(stream):
            from tqdm.auto import tqdm

            self._bar = tqdm(total=total, initial=initial, desc=desc, unit=unit, file=stream,
                             leave=self.depth == 0, dynamic_ncols=True, mininterval=0.5,
                             unit_scale=unit_scale)
        elif not log_each:
            self._log(f"{self._count()} {_plural(unit)}" + (" (resumed)" if initial else ""))

    # -- log lines ------------------------------------------------------------------------
    def _log(self, message: str) -> None:
        now = self._clock()
        self._last_line = now
        indent = "  " * self.depth
        stream = _stream()
        print(f"[{now - _t0:7.1f} s] {indent}{self.desc}: {message}", file=stream, flush=True)

    def _count(self) -> str:
        return f"{self.n}/{self.total}" if self.total is not None else f"{self.n}"

    def _rate(self) -> str:
        done = self.n - self._initial
        elapsed = self._clock() - self._start
        if done <= 0 or elapsed <= 0:
            return ""
        per_item = elapsed / done
        rate = (f"{per_item:.3g} s/{self.unit}" if per_item >= 1.0
                else f"{1.0 / per_item:.3g} {_plural(self.unit)}/s")
        text = f", {rate}"
        if self.total is not None and self.n < self.total:
            text += f", ~{_duration(per_item * (self.total - self.n))} left"
        return text

    # -- the loop's side ------------------------------------------------------------------
    def begin(self, label: str | None = None) -> None:
        """An item starts (its name shown beside the bar, and logged with ``log_each``)."""
        self._label = label
        self._item_start = self._clock()
        if not self.enabled:
            return
        if self._bar is not None:
            if label is not None:
                self._bar.set_postfix_str(label)
        elif self.log_each:
            name = f" {label}" if label is not None else ""
            self._log(f"{self.unit} {self.n + 1}{'' if self.total is None else f'/{self.total}'}{name} ...")

    def update(self, n: int = 1) -> None:
        """``n`` items are done."""
        self.n += n
        if not self.enabled:
            return
        if self._bar is not None:
            self._bar.update(n)
            return
        if self.log_each:
            name = f" {self._label}" if self._label is not None else ""
            total = "" if self.total is None else f"/{self.total}"
            self._log(f"{self.unit} {self.n}{total}{name} done in {_duration(self._clock() - self._item_start)}")
            return
        last = self.total is not None and self.n >= self.total
        if last or self._clock() - self._last_line >= _settings["min_interval_s"]:
            pct = f" ({100.0 * self.n / self.total:.0f} %)" if self.total else ""
            self._log(f"{self._count()} {_plural(self.unit)}{pct}{self._rate()}"
                      + (f" in {_duration(self._clock() - self._start)}" if last else ""))

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        if self._bar is not None:
            self._bar.close()
        if self in _open:
            _open.remove(self)

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def track(items: Iterable[T], desc: str, *, total: int | None = None, unit: str = "item",
          label: Callable[[T], str] | None = None, log_each: bool = False,
          disable: bool = False) -> Iterator[T]:
    """Iterate over ``items`` showing progress (see :class:`Progress` for the arguments).

    ``label(item)`` names an item beside the bar and in the ``log_each`` lines.
    """
    if total is None and hasattr(items, "__len__"):
        total = len(items)  # type: ignore[arg-type]
    with Progress(desc, total, unit=unit, log_each=log_each, disable=disable) as bar:
        for item in items:
            bar.begin(label(item) if label is not None else None)
            yield item
            bar.update(1)
