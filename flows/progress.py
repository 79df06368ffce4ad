"""Progress for long stages: a bar with counts on a terminal, plain log lines when piped."""
from __future__ import annotations

import logging
import sys
import time
from typing import Iterable, Iterator, TypeVar

logger = logging.getLogger("reefmap.progress")
T = TypeVar("T")

_mode = "auto"


def set_mode(mode: str) -> None:
    global _mode
    _mode = mode


class Progress:
    """``with Progress(total, "develop") as p: ... p.update(1)``."""

    def __init__(self, total: int, desc: str, unit: str = "frames"):
        self.total, self.desc, self.unit = total, desc, unit
        self.n = 0
        self._bar = None
        self._last_log = 0.0
        mode = _mode
        if mode == "auto":
            mode = "bar" if sys.stderr.isatty() else "log"
        self.mode = mode

    def __enter__(self):
        if self.mode == "bar":
            from tqdm import tqdm

            self._bar = tqdm(total=self.total, desc=self.desc, unit=f" {self.unit}", leave=False)
        return self

    def set_total(self, total: int) -> None:
        """A total learnt after the start (the simulator reports it with its first frame)."""
        self.total = total
        if self._bar is not None:
            self._bar.total = total

    def update(self, k: int = 1, **postfix) -> None:
        self.n += k
        if self._bar is not None:
            self._bar.update(k)
            if postfix:
                self._bar.set_postfix(postfix, refresh=False)
        elif self.mode == "log":
            now = time.monotonic()
            if self.n == self.total or now - self._last_log > 5.0:
                self._last_log = now
                extra = " ".join(f"{k}={v}" for k, v in postfix.items())
                logger.info("%s: %d/%d %s %s", self.desc, self.n, self.total, self.unit, extra)

    def __exit__(self, *exc):
        if self._bar is not None:
            self._bar.close()
        return False


def track(futures: list, desc: str, unit: str = "frames") -> list:
    """Results in submission order, with progress as they finish. Entries may be Prefect
    futures or results already at hand (StageSpec.map_cached's cache hits)."""
    from prefect.futures import PrefectFuture, as_completed

    pending = [f for f in futures if isinstance(f, PrefectFuture)]
    with Progress(len(futures), desc, unit) as p:
        if len(pending) < len(futures):
            p.update(len(futures) - len(pending))
        for _ in as_completed(pending):
            p.update(1)
    return [f.result() if isinstance(f, PrefectFuture) else f for f in futures]
