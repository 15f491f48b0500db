"""Exact resume: a training run killed with SIGKILL (between epochs, then at a random step) and resumed as the
README says (`train.py ... ckpt_path=RUN/checkpoints/last.ckpt`: it continues in RUN) ends with the files of
the uninterrupted run: the same final metrics, submission, held-out report and best checkpoint."""

import importlib.util
import json
import os
import signal
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from lightning.pytorch.callbacks import Callback
from omegaconf import OmegaConf

from nebp_lightning.cli import CONFIG_DIR, run_train

ROOT = Path(__file__).resolve().parents[1]
EPOCHS, STEPS_PER_EPOCH = 2, 6  # 2 training scenes of 12 frames in windows of 4
TINY = [
    "experiment=nebp_plus", "tracker=particle", "tracker.params.num_particles=100", "data.window_length=4",
    "data.synthetic.num_train_scenes=2", "data.synthetic.num_val_scenes=1", "data.synthetic.num_test_scenes=1",
    "data.synthetic.scene_seconds=6", "data.synthetic.objects_per_scene=12", f"trainer.max_epochs={EPOCHS}",
    "progress=false", "trainer.enable_progress_bar=false",
]
RESULTS = ("metrics_summary.json", "tracking_results.json", "test/metrics_summary.json", "test/tracking_results.json")


class KillAt(Callback):
    """SIGKILL the process after training step `step` (global step) or when epoch `epoch` starts."""

    def __init__(self, step: int | None = None, epoch: int | None = None) -> None:
        self.step, self.epoch = step, epoch

    def on_train_batch_end(self, trainer, *args) -> None:
        if trainer.global_step == self.step:
            os.kill(os.getpid(), signal.SIGKILL)

    def on_train_epoch_start(self, trainer, *args) -> None:
        if trainer.current_epoch == self.epoch:
            os.kill(os.getpid(), signal.SIGKILL)


@pytest.fixture(scope="module")
def reference(data_cache, tmp_path_factory):
    """The uninterrupted run."""
    out = tmp_path_factory.mktemp("uninterrupted")
    run_train(compose_train([], out), out)
    return out


def compose_train(overrides, out_dir, **kwargs):
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose("train", overrides=[*TINY, f"paths.output_dir={out_dir}", f"paths.root_dir={ROOT}",
                                           *overrides], **kwargs)


def run_killed(kill: str, out: Path, resume: bool = False) -> None:
    """train.py's run into `out` (resumed from its last.ckpt) in a forked process that SIGKILLs itself at
    `kill` (KillAt's arguments)."""
    overrides = [f"+callbacks.kill._target_={__name__}.KillAt", f"+callbacks.kill.{kill}"]
    if resume:
        overrides.append(f"ckpt_path={out / 'checkpoints' / 'last.ckpt'}")
    pid = os.fork()
    if pid == 0:  # the child never returns into pytest
        code = 1
        try:
            run_train(compose_train(overrides, out), out)
            code = 0
        finally:
            os._exit(code)
    _, status = os.waitpid(pid, 0)
    assert os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGKILL, f"not killed at {kill}: {status}"


def resume(out: Path) -> None:
    """The README's resume command: ckpt_path=RUN/checkpoints/last.ckpt continues in RUN (see
    test_a_resumed_run_continues_in_its_run_directory)."""
    run_train(compose_train([f"ckpt_path={out / 'checkpoints' / 'last.ckpt'}"], out), out)


def best_checkpoint_state(out: Path) -> tuple:
    state = torch.load(out / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)
    (best,) = [v for k, v in state["callbacks"].items() if "val/amota" in k]
    return float(best["best_model_score"]), Path(best["best_model_path"]).name


def assert_same_results(resumed: Path, reference: Path) -> None:
    """The final and every epoch's validation files, the held-out report, the last weights, the best checkpoint."""
    for name in (*RESULTS, *(f"val/epoch_{epoch:03d}/metrics_summary.json" for epoch in range(EPOCHS))):
        got, want = json.loads((resumed / name).read_text()), json.loads((reference / name).read_text())
        for content in (got, want):
            content.pop("eval_time", None)
        assert json.dumps(got, sort_keys=True) == json.dumps(want, sort_keys=True), name
    got, want = (torch.load(out / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)["state_dict"]
                 for out in (resumed, reference))
    assert got.keys() == want.keys() and all(torch.equal(got[k], want[k]) for k in got), "last epoch's weights"
    assert best_checkpoint_state(resumed) == best_checkpoint_state(reference)
    assert sorted(p.name for p in (resumed / "checkpoints").iterdir()) == \
        sorted(p.name for p in (reference / "checkpoints").iterdir())


@settings(max_examples=1, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(step=st.integers(STEPS_PER_EPOCH + 1, EPOCHS * STEPS_PER_EPOCH - 1))
def test_killed_between_epochs_then_inside_an_epoch_and_resumed_ends_as_the_uninterrupted_run(
        reference, tmp_path_factory, step):
    out = tmp_path_factory.mktemp(f"killed_at_{step}")
    run_killed("epoch=1", out)  # after epoch 0's validation and checkpoints, before epoch 1's first step
    assert (out / "checkpoints" / "last.ckpt").is_file() and not (out / "metrics_summary.json").exists()
    run_killed(f"step={step}", out, resume=True)  # the resumed run killed again, at a random step of epoch 1
    assert not (out / "metrics_summary.json").exists()
    resume(out)
    assert_same_results(out, reference)


def test_a_resumed_run_continues_in_its_run_directory(tmp_path):
    """conf/hydra/train.yaml: hydra.run.dir of `ckpt_path=RUN/checkpoints/X.ckpt` is RUN when RUN is a Hydra
    run directory, a new one otherwise (and always without ckpt_path)."""
    spec = importlib.util.spec_from_file_location("train_entry_point", ROOT / "train.py")
    spec.loader.exec_module(importlib.util.module_from_spec(spec))  # registers the resume_run_dir resolver
    run = tmp_path / "outputs" / "run"
    (run / ".hydra").mkdir(parents=True)
    (run / "checkpoints").mkdir()
    elsewhere = tmp_path / "elsewhere" / "checkpoints"
    elsewhere.mkdir(parents=True)
    for ckpt, expected in ((run / "checkpoints" / "last.ckpt", str(run)), (elsewhere / "last.ckpt", None),
                           (None, None)):
        cfg = compose_train([f"ckpt_path={ckpt}" if ckpt else "ckpt_path=null"], tmp_path, return_hydra_config=True)
        run_dir = OmegaConf.select(cfg, "hydra.run.dir")
        if expected:
            assert run_dir == expected
        else:
            assert run_dir.startswith("outputs/nebp_plus/runs/"), run_dir
