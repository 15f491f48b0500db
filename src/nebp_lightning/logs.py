"""What the run directory's log (OUT/train.log, OUT/eval.log: Hydra's file handler on the root logger) holds
beside the console: every Lightning message once, each training epoch's line, every stage with its time and
the metrics table. A SLURM user reads the run directory, not the job's console output.

`lightning_messages_once` drops the console handler that importing Lightning puts on its `lightning` logger:
Lightning's messages also propagate to the root logger, whose handlers (Hydra's console and the run's file)
print them, so every one appeared twice on the console and never only once in the file. `to_run_log` writes
a record to the run's log file alone, for what the console already shows its own way (a progress bar, a
printed table).
"""

from __future__ import annotations

import logging

log = logging.getLogger("nebp_lightning.run")


def lightning_messages_once() -> None:
    """Lightning's messages through the root logger alone (when it has handlers: Hydra's run)."""
    import lightning  # noqa: F401  (its import adds the handler)

    if logging.getLogger().handlers:
        lightning_logger = logging.getLogger("lightning")
        for handler in list(lightning_logger.handlers):
            if isinstance(handler, logging.StreamHandler) and not isinstance(handler, logging.FileHandler):
                lightning_logger.removeHandler(handler)


def run_log_handlers() -> list[logging.FileHandler]:
    """The root logger's file handlers (Hydra's OUT/<job name>.log)."""
    return [h for h in logging.getLogger().handlers if isinstance(h, logging.FileHandler)]


def to_run_log(message: str, level: int = logging.INFO) -> None:
    """`message` (one line or several, e.g. a table) into the run's log file only, not onto the console."""
    handlers = run_log_handlers()
    if not handlers:
        return
    record = log.makeRecord(log.name, level, "(run log)", 0, message, None, None)
    for handler in handlers:
        if record.levelno >= handler.level:
            handler.handle(record)


def report(text: str, title: str | None = None) -> None:
    """A result for people: printed on the console and written to the run's log (there under `title`, so that
    a table starts on a line of its own)."""
    print(text)
    to_run_log(f"{title}:\n{text}" if title else text)
