"""Progress of long stages: a bar on a terminal, periodic lines in a log file, and a timed line per stage.

`bar(iterable, desc)` is tqdm on a terminal; when stderr is not a terminal (a log file, CI) it redraws at
most every 30 s (LOG_INTERVAL), so a log holds a few lines instead of thousands of redraws (train.py's
Lightning progress does the same: lit/progress_bar.py). `stage(name)` prints "name ..." and
"name: done in S s" around a block (table load, detection parse, estimation, evaluation).
"""

from __future__ import annotations

import contextlib
import sys
import time
from typing import Iterable, Iterator, TypeVar

from tqdm.auto import tqdm

from nebp_lightning.logs import to_run_log

T = TypeVar("T")
LOG_INTERVAL = 30.0  # seconds between two lines of progress when stderr is not a terminal


def is_terminal() -> bool:
    """Whether stderr (where progress goes) is a terminal."""
    return bool(getattr(sys.stderr, "isatty", lambda: False)())


def bar(iterable: Iterable[T], desc: str, total: int | None = None, unit: str = "it", enabled: bool = True,
        **kwargs) -> tqdm:
    """A tqdm bar over iterable that degrades to a line every 30 s when stderr is not a terminal."""
    interval = 0.1 if is_terminal() else LOG_INTERVAL
    return tqdm(iterable, desc=desc, total=total, unit=unit, disable=not enabled, mininterval=interval,
                maxinterval=max(interval, 10.0), **kwargs)


@contextlib.contextmanager
def stage(name: str, enabled: bool = True) -> Iterator[None]:
    """Print `name ...` before and `name: done in S s` after the block (to stderr, flushed); the done line also
    goes to the run's log file (`logs.to_run_log`), also with `enabled` false."""
    start = time.perf_counter()
    if enabled:
        print(f"{name} ...", file=sys.stderr, flush=True)
    yield
    done = f"{name}: done in {time.perf_counter() - start:.1f} s"
    if enabled:
        print(done, file=sys.stderr, flush=True)
    to_run_log(done)
