"""eval.py with ckpt_path: the checkpoint it names (a file, or a train.py run directory's selected one), which
settings come from the checkpoint and which from the command line (the model is the checkpoint's; the tracker,
the seed and the data may be set), and the checkpoint's tracker."""

from __future__ import annotations

import copy
import json
import logging
from pathlib import Path
from typing import Any, Iterable, Mapping

from omegaconf import DictConfig, OmegaConf

from nebp_lightning.bp.tracker import MultiClassTracker
from nebp_lightning.data.input_stage import InputStage
from nebp_lightning.data.resolve import DataPaths
from nebp_lightning.errors import CheckpointError, ConfigError, MissingFileError
from nebp_lightning.eval.output_policy import OutputPolicy
from nebp_lightning.hparams import uses_bev_maps
from nebp_lightning.tasks.common import to_plain, write_json
from nebp_lightning.tasks.tracker_params import configured_params, configured_tracker, estimated_params, output_policy
from nebp_lightning.tracking import BACKEND_ONLY_PARAMS, ignored_params, make_tracker


log = logging.getLogger("nebp_lightning.cli")  # the name of these lines in the run logs
SELECTED_CHECKPOINT_FILE = "selected_checkpoint.json"  # train.py's OUT/: the checkpoint selected on validation
SETTINGS_FILE = "checkpoint_settings.json"  # eval.py's OUT/ with ckpt_path: the checkpoint, seed and tracker it ran


def checkpoint_file(ckpt_path: str) -> str:
    """The checkpoint file that `ckpt_path` names: a file as it is; a train.py run directory OUT the checkpoint
    it selected on validation (OUT/selected_checkpoint.json), looked up in OUT/checkpoints/ first, so that a run
    directory moved or copied since still finds its own."""
    run = Path(ckpt_path)
    if not run.is_dir():
        return ckpt_path
    selection = run / SELECTED_CHECKPOINT_FILE
    if not selection.is_file():
        raise MissingFileError(f"ckpt_path={run} is a directory without {SELECTED_CHECKPOINT_FILE}: a train.py run "
                               f"directory writes it when training ends; or name a checkpoint file "
                               f"({run / 'checkpoints'}/epoch_NNN.ckpt)")
    try:
        chosen = json.loads(selection.read_text(encoding="utf-8"))["checkpoint"]
    except (ValueError, KeyError, TypeError) as err:
        raise CheckpointError(f"{selection}: not the file train.py writes (a JSON object with a 'checkpoint' "
                              f"field): {type(err).__name__}: {err}") from err
    if not isinstance(chosen, str) or not chosen:
        raise CheckpointError(f"{selection}: field 'checkpoint' is {chosen!r}: the run selected no checkpoint "
                              f"(no validation, or no model_checkpoint callback); name a checkpoint file")
    for candidate in (run / "checkpoints" / Path(chosen).name, Path(chosen)):
        if candidate.is_file():
            return str(candidate)
    raise MissingFileError(f"ckpt_path={run}: the checkpoint it selected, {chosen} ({selection}), is neither "
                           f"there nor in {run / 'checkpoints'}")


def override_keys(overrides: Iterable[str]) -> list[str]:
    """The config keys or groups that command-line overrides set, in order: `tracker=particle` -> tracker,
    `+tracker.classes.car.gate_sigma=4` -> tracker.classes.car.gate_sigma, `model/scheduler=step` -> model/scheduler."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    return [o.key_or_group for o in OverridesParser.create().parse_overrides(list(overrides))]


def _within(key: str, root: str) -> bool:
    return key == root or key.startswith((f"{root}.", f"{root}/"))


# Command-line keys that make eval.py with ckpt_path estimate the BP parameters and the input stage (or read
# them from the file) instead of taking the checkpoint's; a tracker key set to the checkpoint's own value
# does not (the estimate would repeat the one the checkpoint holds).
REESTIMATE_KEYS = ("data.train_split", "data.train_detections", "tracker.params_file", "tracker.estimate",
                   "tracker.estimate_outliers")


def reestimate_keys(cfg: DictConfig, checkpoint_tracker_cfg: Mapping, keys: Iterable[str]) -> list[str]:
    """The command-line keys of REESTIMATE_KEYS that ask for other BP parameters than the checkpoint's."""
    def same_as_checkpoint(key: str) -> bool:
        name = key[len("tracker."):] if key.startswith("tracker.") else None
        return name is not None and name in checkpoint_tracker_cfg \
            and OmegaConf.select(cfg, key) == checkpoint_tracker_cfg[name]

    return [key for key in keys if key in REESTIMATE_KEYS and not same_as_checkpoint(key)]


def refuse_model_overrides(keys: Iterable[str], ckpt_path: str) -> None:
    """eval.py with ckpt_path: the model (networks, feature switches, losses, optimizer) is the checkpoint's
    and cannot change once trained; a command-line `model...` override is refused, naming the key."""
    for key in keys:
        if _within(key, "model"):
            raise ConfigError(f"{key}: with ckpt_path={ckpt_path} the model is the checkpoint's (its networks and "
                              f"feature switches are fixed once trained, its training settings are spent); "
                              f"drop the override, or train a model with it (train.py)")


_MISSING = object()


def _copy_key(target: dict, source: Mapping, path: tuple[str, ...]) -> None:
    """target[path] = source[path] (dicts created on the way), or target's entry removed when source has none."""
    node: Any = source
    for part in path:
        node = node.get(part, _MISSING) if isinstance(node, Mapping) else _MISSING
    parent = target
    for part in path[:-1]:
        if not isinstance(parent.get(part), dict):
            parent[part] = {}
        parent = parent[part]
    if node is _MISSING:
        parent.pop(path[-1], None)
    else:
        parent[path[-1]] = copy.deepcopy(node)


def merged_tracker_cfg(checkpoint_cfg: Mapping, configured: Mapping, keys: Iterable[str]
                       ) -> tuple[dict[str, Any], list[str]]:
    """eval.py with ckpt_path: the tracker config the model was trained with, where each tracker key the
    command line sets comes from the composed config (`configured`): `tracker=particle` sets the backend
    and that backend's own parameters, `tracker/output_policy=X` the policy, `tracker.params_file` the
    file and the policy (null fields read from it); the ROI is always the data's. Returns (config, the
    dotted keys taken from the command line)."""
    merged = copy.deepcopy(dict(checkpoint_cfg))
    for name in ignored_params(merged.get("backend")):  # checkpoints written before these were null
        merged.setdefault("params", {})[name] = None
    paths: list[tuple[str, ...]] = []
    for key in keys:
        if key == "tracker":
            backend_keys = [("params", name) for names in BACKEND_ONLY_PARAMS.values() for name in names]
            paths += [("backend",), *backend_keys]
        elif _within(key, "tracker"):
            path = tuple(key[len("tracker") + 1:].replace("/", ".").split("."))
            paths += [path, ("output_policy",)] if path == ("params_file",) else [path]
    for path in [*paths, ("params", "roi_half_width")]:
        _copy_key(merged, configured, path)
    return merged, list(dict.fromkeys("tracker." + ".".join(path) for path in paths))


def checkpoint_tracker(cfg: DictConfig, hparams: Mapping, keys: list[str], paths: DataPaths, out_dir: Path,
                       progress: bool) -> tuple[MultiClassTracker, InputStage | None, OutputPolicy, dict]:
    """eval.py with ckpt_path: (tracker, input stage, output policy, tracker config) where the command line wins over the
    checkpoint for the tracker's backend and parameters, the seed and the data (its train split or a
    tracker.params_file re-estimate the BP parameters and the input stage); logs one line per setting
    saying where it came from."""
    ckpt = cfg.ckpt_path
    networks = dict(hparams["networks"])
    if hparams.get("bev_available", True) and uses_bev_maps(networks) and paths.bev in (None, "none", "None", ""):
        raise ConfigError(f"data.bev={paths.bev}: the networks of ckpt_path={ckpt} were trained with the shape and "
                          f"heat features of BEV maps; give the data's maps (data.bev=DIR), or evaluate a model "
                          f"trained with data.bev=none")
    tracker_cfg, from_command_line = merged_tracker_cfg(hparams["tracker"], to_plain(cfg.tracker), keys)
    seed = int(cfg.seed) if "seed" in keys else int(hparams.get("seed", 0))
    configured_tracker(tracker_cfg, {}, seed)  # a bad tracker config fails before class_params.yaml
    stage_cfg = to_plain(cfg.get("input_stage"))
    lines = [f"networks from the checkpoint {ckpt}: {networks}",
             f"tracker.backend={tracker_cfg.get('backend')} from the "
             + ("command line" if "tracker.backend" in from_command_line else "checkpoint")]
    lines += [f"{key}={OmegaConf.select(cfg, key)} from the command line" for key in from_command_line
              if key != "tracker.backend"]
    lines.append("the other tracker settings from the checkpoint")
    lines.append(f"seed={seed} from the " + ("command line" if "seed" in keys else "checkpoint"))
    data_keys = [key for key in keys if _within(key, "data")]
    lines.append(f"data: split {paths.split!r} of {paths.dataroot} from the "
                 + (f"command line ({', '.join(data_keys)})" if data_keys else "config (a checkpoint holds no data)"))
    reestimate = reestimate_keys(cfg, hparams["tracker"], keys)
    if reestimate:
        estimated, stage = estimated_params(paths, tracker_cfg, out_dir, stage_cfg, progress)
        lines.append(f"BP parameters and input stage from the command line ({', '.join(reestimate)}): "
                     + (f"read from {tracker_cfg['params_file']}" if tracker_cfg.get("params_file")
                        else f"estimated on split {paths.train_split!r}" if paths.train_split else "the config's"))
    else:
        estimated = hparams.get("class_params") or {}
        stage = InputStage.from_config(stage_cfg, hparams.get("input_stage"))
        lines += [f"{key}={OmegaConf.select(cfg, key)} as the checkpoint's: no new estimate" for key in keys
                  if key in REESTIMATE_KEYS]
        lines.append("BP parameters and input stage from the checkpoint (estimated on its training split)")
    stage_keys = [key for key in keys if _within(key, "input_stage")]
    if stage_keys:
        lines.append(f"input stage settings from the command line: {', '.join(stage_keys)}")
    for line in lines:
        log.info(line)
    params = configured_params(tracker_cfg, estimated)
    # the seed and tracker config.yaml cannot show (a setting the command line leaves is the checkpoint's)
    set_by_command_line = sorted({*from_command_line, *({"seed"} & set(keys))})
    write_json(out_dir / SETTINGS_FILE, {"checkpoint": str(ckpt), "seed": seed, "tracker": tracker_cfg,
                                         "from_command_line": set_by_command_line})
    return make_tracker(tracker_cfg, params, seed), stage, output_policy(tracker_cfg), tracker_cfg


def trained_lr(ckpt_path: str) -> float | None:
    """The learning rate a checkpoint was trained with (its optimizer's initial one), None if it holds none."""
    from nebp_lightning.lit.checkpoint import read_checkpoint

    groups = [g for state in read_checkpoint(ckpt_path).get("optimizer_states") or [] for g in state["param_groups"]]
    return float(groups[0].get("initial_lr", groups[0]["lr"])) if groups else None


def drop_affinity_term(module, ckpt_path: str) -> None:
    """eval.affinity=false: the checkpoint's NEBP+ networks without their affinity network, so f_rho = 0 and
    the messages are enhanced by the false-alarm coefficient alone (paper Sec. III-C with relu(f_rho) = 0)."""
    if getattr(module.networks, "affinity", None) is None:
        raise ConfigError(f"eval.affinity=false: the networks of ckpt_path={ckpt_path} have no affinity network of "
                          "NEBP+ to remove (an NEBP GNN, or a row trained without it)")
    module.networks.affinity, module.networks.use_affinity = None, False
