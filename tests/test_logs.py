"""The run's log beside the console: Lightning's messages once, what only the log file gets, stage times."""

import io
import logging

import pytest

from nebp_lightning.logs import lightning_messages_once, report, to_run_log
from nebp_lightning.progress import stage


@pytest.fixture
def hydra_logging(tmp_path):
    """The root logger as Hydra sets it up for a run: a console handler and the run's file (OUT/train.log)."""
    import lightning  # noqa: F401  (its import puts its own console handler on the `lightning` logger)

    root, lightning_logger = logging.getLogger(), logging.getLogger("lightning")
    saved = root.handlers[:], root.level, lightning_logger.handlers[:]
    streams = [(handler, handler.stream) for handler in lightning_logger.handlers if hasattr(handler, "stream")]
    console, path = io.StringIO(), tmp_path / "train.log"
    root.handlers = [logging.StreamHandler(console), logging.FileHandler(path)]
    root.setLevel(logging.INFO)
    yield console, path
    for handler in root.handlers:
        handler.close()
    root.handlers, lightning_logger.handlers = saved[0], saved[2]
    root.setLevel(saved[1])
    for handler, stream in streams:
        handler.setStream(stream)


def _printed(message):
    """How often `message`, logged by Lightning, lands on a console (every stream handler on its way but files)."""
    shown = io.StringIO()
    for name in ("lightning", ""):
        for handler in logging.getLogger(name).handlers:
            if type(handler) is logging.StreamHandler:
                handler.setStream(shown)
    logging.getLogger("lightning.pytorch.utilities.rank_zero").info(message)
    return shown.getvalue().count(message)


def test_a_lightning_message_is_printed_once_and_reaches_the_run_log(hydra_logging):
    _, path = hydra_logging
    assert _printed("GPU available: False, used: False") == 2  # Lightning's own handler and Hydra's console
    lightning_messages_once()
    assert _printed("TPU available: False, using: 0 TPU cores") == 1
    assert path.read_text().count("TPU available") == 1


def test_the_run_log_gets_stage_times_and_tables_the_console_shows_its_own_way(hydra_logging, capsys):
    console, path = hydra_logging
    to_run_log("epoch 0: step 6, val/amota=0.9133")
    with stage("estimating the input stage"):
        pass
    report("class  amota\noverall  0.913", "metrics of split 'synth_val'")
    log = path.read_text()
    assert "epoch 0: step 6, val/amota=0.9133" in log
    assert "estimating the input stage: done in 0.0 s" in log
    assert "metrics of split 'synth_val':\nclass  amota\noverall  0.913\n" in log
    assert console.getvalue() == ""  # the console: the printed table and the stage lines on stderr
    captured = capsys.readouterr()
    assert captured.out == "class  amota\noverall  0.913\n" and "done in 0.0 s" in captured.err
