"""Progress of long jobs (collect, pretrain, train) that a person can follow in a terminal and in a log file.

On a terminal it is a tqdm bar. When the output is not a terminal (a log file, CI, ``make demo > log``), a bar
would print nothing readable, so it prints one line every ``every_percent`` percent instead::

    train cartpole-swingup:  25% (5,000/20,000 env steps), 41.2/s, 2 min elapsed, about 6 min left
"""

from __future__ import annotations

import sys
import time
from typing import Any, TextIO

from tqdm.auto import tqdm


class LineProgress:
    """A tqdm-like counter that writes one line every ``every_percent`` percent (and at the end).

    :param total: the count at completion
    :param initial: the count already done (a resumed job)
    :param desc: what is counted, printed first
    :param unit: unit of the count
    :param every_percent: percent between two lines
    :param file: where lines go (default ``sys.stderr``, like tqdm)
    """

    def __init__(self, total: int, initial: int = 0, desc: str = "", unit: str = "it", every_percent: float = 5.0,
                 file: TextIO | None = None) -> None:
        self.total, self.n, self.desc, self.unit = max(int(total), 1), int(initial), desc, unit
        self.every, self.file = every_percent, file
        self._start, self._start_n = time.perf_counter(), self.n
        self._next = self._next_mark(self.n)
        self.postfix = ""

    def _next_mark(self, n: int) -> float:
        step = self.total * self.every / 100
        return (int(n / step) + 1) * step

    def update(self, n: int = 1) -> None:
        self.n += n
        if self.n >= self._next or self.n >= self.total:
            self._next = self._next_mark(self.n)
            self._write()

    def set_postfix(self, values: dict[str, Any], refresh: bool = False) -> None:
        self.postfix = ", ".join(f"{key} {value}" for key, value in values.items())

    def _write(self) -> None:
        elapsed = time.perf_counter() - self._start
        rate = (self.n - self._start_n) / elapsed if elapsed > 0 else 0.0
        left = (self.total - self.n) / rate if rate > 0 else float("nan")
        line = (f"{self.desc}: {100 * min(self.n / self.total, 1.0):3.0f}% ({self.n:,}/{self.total:,} {self.unit}), "
                f"{rate:.3g}/s, {_minutes(elapsed)} elapsed" + (f", about {_minutes(left)} left"
                                                                if self.n < self.total and left == left else ""))
        if self.postfix:
            line += f" [{self.postfix}]"
        print(line, file=self.file or sys.stderr, flush=True)

    def close(self) -> None:
        pass


def _minutes(seconds: float) -> str:
    return f"{seconds:.0f} s" if seconds < 90 else f"{seconds / 60:.0f} min"


def progress_bar(total: int, initial: int = 0, desc: str = "", unit: str = "it", disable: bool = False,
                 file: TextIO | None = None) -> Any:
    """A tqdm bar on a terminal, a :class:`LineProgress` otherwise, or a silent one with ``disable``.

    :return: an object with ``update(n)``, ``set_postfix(dict)`` and ``close()``
    """
    stream = file or sys.stderr
    if disable or stream.isatty():
        return tqdm(total=total, initial=initial, desc=desc, unit=unit, disable=disable, dynamic_ncols=True,
                    file=stream)
    return LineProgress(total, initial, desc, unit, file=stream)
