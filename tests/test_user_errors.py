"""Bad data, config and checkpoints as users meet them: `eval.py` / `train.py` end with one message naming the
file and the field, exit code 2, no traceback and no result file; internal errors keep their traceback."""

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir

from nebp_lightning.cli import CONFIG_DIR, run_eval, run_train
from nebp_lightning.data.resolve import resolve_data
from nebp_lightning.errors import ConfigError, exit_on_user_error

ROOT = Path(__file__).resolve().parents[1]
SYNTHETIC = {"num_train_scenes": 2, "num_val_scenes": 1, "num_test_scenes": 1, "scene_seconds": 6,
             "objects_per_scene": 12}
SMALL = [f"data.synthetic.{key}={value}" for key, value in SYNTHETIC.items()] + ["progress=false"]
RESULT_FILES = ("tracking_results.json", "metrics_summary.json", "tracking_stats.json", "class_params.yaml")


@pytest.fixture(scope="module")
def paths(tmp_path_factory):
    """The resolved paths of a tiny generated data set (NEBP_DATA_CACHE points at it for the module)."""
    old = os.environ.get("NEBP_DATA_CACHE")
    os.environ["NEBP_DATA_CACHE"] = str(tmp_path_factory.mktemp("cache"))
    yield resolve_data({"kind": "synthetic", "synthetic": SYNTHETIC})
    if old is None:
        os.environ.pop("NEBP_DATA_CACHE")
    else:
        os.environ["NEBP_DATA_CACHE"] = old


def compose_config(name, overrides, out_dir):
    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose(name, overrides=[f"paths.output_dir={out_dir}", f"paths.root_dir={ROOT}", *overrides])


def user_error(run, capsys):
    """stderr of `run()` under the entry points' wrapper, asserting exit code 2 and no traceback."""
    with pytest.raises(SystemExit) as exit_info:
        exit_on_user_error(run)()
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    (line,) = [line for line in err.splitlines() if line.startswith("Error: ")]
    return line


def assert_no_result_file(out_dir):
    written = [name for name in RESULT_FILES if (out_dir / name).exists()]
    assert not written, written


def _first_box(content):
    return next(boxes[0] for boxes in content["results"].values() if boxes)


def _set(field, value):
    def mutate(content):
        _first_box(content)[field] = value
        return json.dumps(content).encode()
    return mutate


def _delete(field):
    def mutate(content):
        del _first_box(content)[field]
        return json.dumps(content).encode()
    return mutate


def _percent_scores(content):
    for boxes in content["results"].values():
        for box in boxes:
            box["detection_score"] *= 100.0
    return json.dumps(content).encode()


def _unknown_token(content):
    content["results"]["no-such-sample"] = []
    return json.dumps(content).encode()


def _huge_integer(content):
    _first_box(content)["translation"][0] = 123456789.0
    return json.dumps(content).replace("123456789.0", "1" * 401, 1).encode()


def _non_utf8(content):
    _first_box(content)["detection_name"] = "c@r"
    return json.dumps(content).encode().replace(b"c@r", b"c\xffr", 1)


BAD_DETECTIONS = {  # kind: (mutation of the evaluated split's detection file, what the message must say)
    "missing field": (_delete("velocity"), r"\[0\]\.velocity: missing"),
    "wrong type": (_set("detection_score", "high"), r"\[0\]\.detection_score: expected a number"),
    "boolean as number": (_set("translation", [True, 1.0, 2.0]), r"\[0\]\.translation: expected"),
    "NaN": (_set("detection_score", float("nan")), r"\[0\]\.detection_score: not finite"),
    "inf": (_set("velocity", [float("inf"), 0.0]), r"\[0\]\.velocity: not finite"),
    "score above 1": (_set("detection_score", 1.7), r"\[0\]\.detection_score: 1.7 is outside \[0, 1\]"),
    "percent scores": (_percent_scores, r"detection_score: .* percentages"),
    "401-digit integer": (_huge_integer, r"\[0\]\.translation: not finite"),
    "deep nesting": (lambda c: b'{"results": {"s": ' + b"[" * 100000 + b"]" * 100000 + b"}}", "nested too deeply"),
    "truncated": (lambda c: json.dumps(c).encode()[:5000], "not valid JSON"),
    "not UTF-8": (_non_utf8, r"not valid UTF-8 at byte offset \d+ \(line 1, byte 0xff\)"),
    "unknown sample token": (_unknown_token, r"results\['no-such-sample'\]: sample token is not in the data set"),
    "unknown class": (_set("detection_name", "tank"), r"\[0\]\.detection_name: 'tank' is not"),
}


@pytest.mark.parametrize("kind", sorted(BAD_DETECTIONS))
def test_bad_detections_name_file_and_field_without_traceback_or_result(kind, paths, tmp_path, capsys):
    mutate, message = BAD_DETECTIONS[kind]
    bad = tmp_path / "bad_val.json"
    bad.write_bytes(mutate(json.loads(Path(paths.detections).read_text())))
    out = tmp_path / "run"
    cfg = compose_config("eval", ["experiment=bp", "data=nuscenes", f"data.dataroot={paths.dataroot}",
                                  f"data.version={paths.version}", f"data.split={paths.split}",
                                  f"data.detections={bad}",
                                  f"data.train_split={paths.train_split}",
                                  f"data.train_detections={paths.train_detections}", "progress=false"], out)
    line = user_error(lambda: run_eval(cfg, out), capsys)
    assert str(bad) in line and re.search(message, line), line
    assert_no_result_file(out)


@pytest.mark.parametrize("overrides,message", [
    (["data=nuscenes"], r"data=nuscenes needs .*data\.dataroot"),
    (["data.split=no_such_split"], r"no detections for split 'no_such_split'; splits are"),
    (["tracker.backend=kalman"], r"tracker\.backend must be 'particle' or 'gaussian', got 'kalman'"),
    (["input_stage.score_threshold=2"], r"input_stage\.score_threshold must lie in \[0, 1\], got 2"),
    (["+tracker.classes.car.detection_probability=0.5"], r"unknown tracker parameter.*detection_probability"),
    (["tracker.params_file=no_such_params.yaml"], r"tracker parameter file no_such_params\.yaml does not exist"),
    (["data.synthetic.scene_seconds=-1"], r"SyntheticConfig\.scene_seconds must be positive"),
])
def test_bad_eval_configs_name_the_key(overrides, message, paths, tmp_path, capsys):
    out = tmp_path / "run"
    cfg = compose_config("eval", ["experiment=bp", *(SMALL if overrides != ["data=nuscenes"] else []), *overrides],
                         out)
    line = user_error(lambda: run_eval(cfg, out), capsys)
    assert re.search(message, line), line
    assert_no_result_file(out)


def test_a_config_error_inside_hydra_instantiate_is_a_user_error(paths, tmp_path, capsys):
    """model.loss.u is checked in the module's constructor: Hydra's InstantiationException wraps it."""
    cfg = compose_config("train", ["experiment=nebp_plus", *SMALL, "model.loss.u=3", "trainer.max_epochs=1"], tmp_path)
    line = user_error(lambda: run_train(cfg, tmp_path), capsys)
    assert re.search(r"model\.loss\.u must lie in \[0, 1\].*got 3", line), line
    assert not (tmp_path / "checkpoints").exists() and not (tmp_path / "tracking_results.json").exists()


def _text_file(path):
    path.write_text("not a checkpoint\n")


def _other_archive(path):
    torch.save({"weights": torch.zeros(2)}, path)  # a torch archive, not train.py's


def _truncated_archive(path):
    torch.save({"state_dict": {"w": torch.zeros(1000)}, "hyper_parameters": {}, "epoch": 0}, path)
    path.write_bytes(path.read_bytes()[:2000])


@pytest.mark.parametrize("write,message", [
    (_text_file, r"is not a checkpoint: not an archive written by torch\.save \(17 bytes\)"),
    (_other_archive, r"is not a checkpoint written by train\.py \(no state_dict, hyper_parameters, epoch\)"),
    (_truncated_archive, r"is not a checkpoint|cannot be read as a checkpoint"),
    (None, r"does not exist"),
])
@pytest.mark.parametrize("script", ["eval", "train"])
def test_a_file_that_is_not_a_checkpoint_names_the_path_and_why(script, write, message, paths, tmp_path, capsys):
    ckpt = tmp_path / "model.ckpt"
    if write is not None:
        write(ckpt)
    out = tmp_path / "run"
    cfg = compose_config(script, ["experiment=nebp_plus", *SMALL, f"ckpt_path={ckpt}"], out)
    run = run_eval if script == "eval" else run_train
    line = user_error(lambda: run(cfg, out), capsys)
    assert f"ckpt_path={ckpt}" in line and re.search(message, line), line
    assert_no_result_file(out)


@pytest.mark.parametrize("selection,message", [
    (None, r"is a directory without selected_checkpoint\.json: a train\.py run directory writes it"),
    ('{"checkpoint": ', r"selected_checkpoint\.json: not the file train\.py writes .*JSONDecodeError"),
    ('{"monitor": "val/amota"}', r"selected_checkpoint\.json: not the file train\.py writes .*KeyError"),
    ('{"checkpoint": null}', r"field 'checkpoint' is None: the run selected no checkpoint"),
    ('{"checkpoint": "/gone/checkpoints/epoch_003.ckpt"}',
     r"the checkpoint it selected, /gone/checkpoints/epoch_003\.ckpt .* is neither there nor in .*run/checkpoints"),
])
def test_a_run_directory_as_ckpt_path_without_its_selected_checkpoint_names_the_file(selection, message, paths,
                                                                                    tmp_path, capsys):
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    if selection is not None:
        (run / "selected_checkpoint.json").write_text(selection)
    out = tmp_path / "eval"
    cfg = compose_config("eval", ["experiment=nebp_plus", *SMALL, f"ckpt_path={run}"], out)
    line = user_error(lambda: run_eval(cfg, out), capsys)
    assert re.search(message, line), line
    assert_no_result_file(out)


def test_a_run_directory_finds_its_selected_checkpoint_also_after_a_move(tmp_path):
    from nebp_lightning.tasks.checkpoint_settings import checkpoint_file

    original = tmp_path / "outputs" / "run"
    (original / "checkpoints").mkdir(parents=True)
    for name in ("epoch_002.ckpt", "epoch_004.ckpt", "last.ckpt"):
        (original / "checkpoints" / name).write_bytes(b"")
    (original / "selected_checkpoint.json").write_text(
        json.dumps({"checkpoint": str(original / "checkpoints" / "epoch_004.ckpt")}))
    assert checkpoint_file(str(original)) == str(original / "checkpoints" / "epoch_004.ckpt")
    copied = tmp_path / "archive" / "run"
    shutil.copytree(original, copied)  # the copy reads its own, not the original's
    assert checkpoint_file(str(copied)) == str(copied / "checkpoints" / "epoch_004.ckpt")
    moved = tmp_path / "moved"
    original.rename(moved)
    assert checkpoint_file(str(moved)) == str(moved / "checkpoints" / "epoch_004.ckpt")
    assert checkpoint_file(str(moved / "checkpoints" / "last.ckpt")) == str(moved / "checkpoints" / "last.ckpt")


def test_train_py_resuming_from_a_directory_names_the_file_it_wants(paths, tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    out = tmp_path / "train"
    cfg = compose_config("train", ["experiment=nebp_plus", *SMALL, f"ckpt_path={run}"], out)
    line = user_error(lambda: run_train(cfg, out), capsys)
    assert f"ckpt_path={run} is a directory, not a checkpoint file" in line and "checkpoints/last.ckpt" in line, line
    assert_no_result_file(out)


def test_internal_errors_keep_their_traceback(monkeypatch):
    def broken():
        raise RuntimeError("an internal error")

    def bad_config():
        raise ConfigError("a user error")

    with pytest.raises(RuntimeError, match="an internal error"):
        exit_on_user_error(broken)()
    monkeypatch.setenv("HYDRA_FULL_ERROR", "1")  # the user error propagates: Hydra prints its traceback
    with pytest.raises(ConfigError, match="a user error"):
        exit_on_user_error(bad_config)()


def _run(script, args):
    env = {**os.environ, "MPLBACKEND": "Agg"}
    return subprocess.run([sys.executable, str(ROOT / script), *args], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=300)


def test_eval_py_exits_2_with_the_message(paths, tmp_path):
    """The entry point as users run it (train.py wraps its task function the same way; one process start costs
    several seconds, so the other kinds run in this process through the same wrapper)."""
    bad = tmp_path / "bad_val.json"
    bad.write_bytes(_set("detection_score", 57.0)(json.loads(Path(paths.detections).read_text())))
    out = tmp_path / "eval"
    args = ["experiment=bp", "data=nuscenes", f"data.dataroot={paths.dataroot}", f"data.version={paths.version}",
            f"data.split={paths.split}", f"data.detections={bad}", "progress=false", f"hydra.run.dir={out}"]
    proc = _run("eval.py", args)
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr
    assert re.search(rf"Error: {re.escape(str(bad))}: results\['[^']+'\]\[0\]\.detection_score: 57.0 is outside",
                     proc.stderr), proc.stderr[-3000:]
    assert_no_result_file(out)
