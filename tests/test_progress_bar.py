"""train.py's progress callback (conf/callbacks/progress_bar.yaml): with stderr a log file, a line every
`interval` seconds and at the end of each epoch instead of a bar's redraws; on a terminal, Lightning's bar on
stderr."""

import io
import re
import sys

import lightning
import pytest
import torch
from torch.utils.data import DataLoader

from nebp_lightning.lit import progress_bar
from nebp_lightning.lit.progress_bar import ProgressBar

STEPS, VAL_BATCHES, EPOCHS = 10, 2, 2
TRAIN_SECONDS, VAL_SECONDS = 10.0, 40.0  # what one training step and one validation batch take on the fake clock


class Clock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


class Tiny(lightning.LightningModule):
    """Ten training steps and two validation batches per epoch, each moving the clock on."""

    def __init__(self, clock: Clock) -> None:
        super().__init__()
        self.layer = torch.nn.Linear(2, 1)
        self.clock = clock

    def training_step(self, batch, batch_idx):
        self.clock.now += TRAIN_SECONDS
        loss = self.layer(batch).pow(2).mean()
        self.log("train/loss", loss, prog_bar=True, on_step=True, on_epoch=True)
        return loss

    def validation_step(self, batch, batch_idx):
        self.clock.now += VAL_SECONDS
        self.log("val/amota", 0.5, prog_bar=True)

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.01)

    def train_dataloader(self):
        return DataLoader(torch.randn(2 * STEPS, 2), batch_size=2)

    def val_dataloader(self):
        return DataLoader(torch.randn(2 * VAL_BATCHES, 2), batch_size=2)


def fit(monkeypatch) -> None:
    clock = Clock()
    monkeypatch.setattr(progress_bar, "_now", clock)
    trainer = lightning.Trainer(max_epochs=EPOCHS, callbacks=[ProgressBar(interval=30.0)], logger=False,
                                enable_checkpointing=False, enable_model_summary=False, num_sanity_val_steps=0,
                                accelerator="cpu", devices=1)
    trainer.fit(Tiny(clock))


def test_off_a_terminal_a_line_every_interval_and_at_each_epochs_end(monkeypatch, capsys):
    fit(monkeypatch)  # capsys: stderr is not a terminal
    err = capsys.readouterr().err
    assert "\r" not in err  # no redraws
    lines = [line for line in err.splitlines() if re.match(r"(Epoch \d+: step|Validation: batch) ", line)]
    # every 3 steps (30 s), each validation batch (40 s), the epoch's end (after its validation)
    per_epoch = ["step 3/10, 00:30 elapsed", "step 6/10, 01:00 elapsed", "step 9/10, 01:30 elapsed",
                 "batch 1/2, 00:40 elapsed", "batch 2/2, 01:20 elapsed", "step 10/10, 03:00 elapsed"]
    expected = [f"Epoch {epoch}: {part}" if part.startswith("step") else f"Validation: {part}"
                for epoch in range(EPOCHS) for part in per_epoch]
    assert [line[:len(want)] for line, want in zip(lines, expected)] == expected and len(lines) == len(expected)
    epoch_end = lines[len(per_epoch) - 1]
    assert re.search(r"train/loss_step=[-0-9.e]+", epoch_end) and "val/amota=0.5" in epoch_end
    assert "train/loss_step=" in lines[0] and "v_num" not in err


class FakeTerminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_on_a_terminal_lightnings_bar_is_drawn_on_stderr(monkeypatch, capsys):
    terminal = FakeTerminal()
    monkeypatch.setattr(sys, "stderr", terminal)
    fit(monkeypatch)
    drawn = terminal.getvalue()
    assert "\r" in drawn and f"{STEPS}/{STEPS}" in drawn and "Epoch 1" in drawn and "train/loss_step=" in drawn
    assert not re.search(r"step \d+/\d+, .* elapsed", drawn)  # no periodic lines
    assert "Epoch" not in capsys.readouterr().out  # not on stdout, where Lightning draws its own


@pytest.mark.parametrize("choice,bars", [([], {"ProgressBar"}), (["callbacks=[default,rich_progress_bar]"],
                                                                 {"RichProgressBar"})])
def test_train_py_has_one_progress_bar_and_none_with_enable_progress_bar_false(choice, bars, tmp_path):
    from lightning.pytorch.callbacks import ProgressBar as Base

    from nebp_lightning.cli import train_callbacks
    from test_configs import composed

    cfg = composed("train", ["experiment=nebp_plus", *choice], tmp_path)
    assert {type(c).__name__ for c in train_callbacks(cfg) if isinstance(c, Base)} == bars
    cfg = composed("train", ["experiment=nebp_plus", *choice, "trainer.enable_progress_bar=false"], tmp_path)
    assert not [c for c in train_callbacks(cfg) if isinstance(c, Base)]
