"""train.py's progress callback: Lightning's tqdm bars on a terminal, a line now and then in a log file.

On a terminal it is Lightning's TQDMProgressBar, drawn on stderr as the stage bars of nebp_lightning.progress
(Lightning draws on stdout, so `train.py > run.log` would fill the log with redraws). When stderr is not a
terminal (`train.py ... > run.log 2>&1`, a SLURM log) there are no bars: a line goes to stderr every
`interval` seconds and at the end of each training epoch,

    Epoch 0: step 120/400, 05:00 elapsed, train/loss_step=0.431
    Epoch 0: step 400/400, 16:40 elapsed, train/loss_step=0.402, val/amota=0.871, train/loss_epoch=0.418
    Validation: batch 3/8, 01:30 elapsed
"""

from __future__ import annotations

import contextlib
import sys
import time
from typing import Any, Callable

from lightning.pytorch.callbacks import TQDMProgressBar
from lightning.pytorch.callbacks.progress.tqdm_progress import Tqdm, convert_inf
from tqdm import tqdm

from nebp_lightning.progress import LOG_INTERVAL, is_terminal

_now = time.monotonic  # the clock of the periodic lines (a test replaces it)


class ProgressBar(TQDMProgressBar):
    """TQDMProgressBar on a terminal; off a terminal a line every `interval` s and at each epoch's end."""

    def __init__(self, interval: float = LOG_INTERVAL, refresh_rate: int = 1, leave: bool = False) -> None:
        super().__init__(refresh_rate=refresh_rate, leave=leave)
        self.interval = interval
        self.lines = False  # decided in setup, when the run's stderr is known
        self._epoch_started = self._val_started = self._last = 0.0
        self._step = 0

    def setup(self, trainer, pl_module, stage: str) -> None:
        super().setup(trainer, pl_module, stage)
        self.lines = not is_terminal()

    def _bar(self, make: Callable[[], Tqdm]) -> Tqdm:
        if self.lines:
            return Tqdm(disable=True)
        with contextlib.redirect_stdout(sys.stderr):  # Lightning's bars open sys.stdout
            return make()

    def init_sanity_tqdm(self) -> Tqdm:
        return self._bar(super().init_sanity_tqdm)

    def init_train_tqdm(self) -> Tqdm:
        return self._bar(super().init_train_tqdm)

    def init_validation_tqdm(self) -> Tqdm:
        return self._bar(super().init_validation_tqdm)

    def init_test_tqdm(self) -> Tqdm:
        return self._bar(super().init_test_tqdm)

    def init_predict_tqdm(self) -> Tqdm:
        return self._bar(super().init_predict_tqdm)

    def _write(self, head: str, done: int, total: float | None, since: float,
               metrics: dict[str, Any] | None = None) -> None:
        self._last = _now()
        parts = [f"{head} {done}/{'?' if total is None else total}",
                 f"{tqdm.format_interval(self._last - since)} elapsed"]
        parts += [f"{key}={value:.4g}" if isinstance(value, float) else f"{key}={value}"
                  for key, value in (metrics or {}).items() if key != "v_num"]
        print(", ".join(parts), file=sys.stderr, flush=True)

    def _due(self) -> bool:
        return self.lines and self.is_enabled and _now() - self._last >= self.interval

    def on_train_epoch_start(self, trainer, *args) -> None:
        super().on_train_epoch_start(trainer, *args)
        self._epoch_started = self._last = _now()
        self._step = 0

    def _write_epoch(self, trainer, pl_module) -> None:
        self._write(f"Epoch {trainer.current_epoch}: step", self._step, convert_inf(self.total_train_batches),
                    self._epoch_started, self.get_metrics(trainer, pl_module))

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx: int) -> None:
        super().on_train_batch_end(trainer, pl_module, outputs, batch, batch_idx)
        self._step = batch_idx + 1
        if self._due():
            self._write_epoch(trainer, pl_module)

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        super().on_train_epoch_end(trainer, pl_module)
        if self.lines and self.is_enabled:
            self._write_epoch(trainer, pl_module)

    def on_validation_start(self, trainer, pl_module) -> None:
        super().on_validation_start(trainer, pl_module)
        self._val_started = _now()

    def on_validation_batch_end(self, trainer, pl_module, outputs, batch, batch_idx: int,
                                dataloader_idx: int = 0) -> None:
        super().on_validation_batch_end(trainer, pl_module, outputs, batch, batch_idx, dataloader_idx)
        if self._due() and not trainer.sanity_checking:
            self._write("Validation: batch", batch_idx + 1, convert_inf(self.total_val_batches_current_dataloader),
                        self._val_started)

    def print(self, *args: Any, sep: str = " ", **kwargs: Any) -> None:
        if not self.lines:
            return super().print(*args, sep=sep, **kwargs)
        print(sep.join(map(str, args)), file=sys.stderr, **kwargs)  # no bar to write above
