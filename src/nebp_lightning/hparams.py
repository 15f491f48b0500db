"""The HPARAMS table of TensorBoard, written alike by train.py and eval.py.

`tensorboard --logdir outputs` shows one table of every run under `outputs/`: BP and the oracles (eval.py),
the ablations and NEBP+ (train.py). TensorBoard takes the table's columns from the experiment summary of one
run, chosen arbitrarily, and sorts them by name, those marked `differs` first. So every run writes one schema
(`columns`): the leading columns, the ablation axes, the tags, the run's label and its task (`LEADING`,
marked `differs`, present even where a run has no value), then the flattened config keys of every package
config file of the model, tracker, data and input-stage groups (`config_columns`: a training run's columns
and an eval run's alike) and the run's own; and the same metric columns (`METRIC_TAGS`): `hp/*`, the metrics
of `data.split` (training: the final validation of the selected checkpoint), and `test/*`, those of the
held-out `data.test_split` (training: OUT/test/; eval.py when it evaluates that split).
"""

from __future__ import annotations

import functools
import hashlib
import re
from pathlib import Path
from typing import Any, Iterable, Mapping

METRIC_KEYS = ("amota", "amotp", "mota", "ids", "recall")
METRIC_TAGS = tuple(f"{prefix}/{key}" for prefix in ("hp", "test") for key in METRIC_KEYS)
AXES = ("features", "u", "lr", "backend", "particles", "seed", "tags")
LEADING = tuple(sorted((*AXES, "run", "task")))  # the first columns of the tab (marked differs, sorted by name)
_STRING_AXES = ("features", "backend", "tags", "run", "task")
AFFINITY_NAMES = ("motion", "box", "shape", "heat", "bp")  # the features a label names (not NEBP's class)
CONFIG_GROUPS = ("model", "tracker", "data", "input_stage")  # the config sections a run's columns flatten


# Overrides left out of a run's label (`run_label`): what does not change what is measured, and the seed and
# split, over which collect_results.py averages or which it shows in a column of its own.
LABEL_IGNORED = ("seed", "ckpt_path", "data.split", "progress", "trainer.enable_progress_bar", "experiment",
                 "paths.root")
MAX_NAME = 120  # characters of a directory name made of overrides (a file system allows 255 bytes)


NAME_CHARS = re.compile(r"[^A-Za-z0-9._@+-]")  # what a run directory's name holds besides (Hydra, shells, Windows)
DROPPED = re.compile(r"[\[\](){}'\"\s]")  # brackets and quotes of list and string values: left out
BOOLEAN = re.compile(r"(?<==)(True|False)$")  # an override's boolean value as Hydra's sweeper writes it


def short_name(text: str) -> str:
    """`text` (the overrides of a run label, e.g. `model.loss.u=0.1,seed=1`) cut for a name: `/` becomes `-`,
    and beyond MAX_NAME characters it is cut and ended by 8 hex digits of its hash (still unique)."""
    name = text.replace("/", "-").replace(" ", "")
    if len(name) > MAX_NAME:
        name = f"{name[:MAX_NAME - 9]}-{hashlib.sha1(text.encode()).hexdigest()[:8]}"
    return name


def directory_name(override_dirname: str) -> str:
    """Hydra's override_dirname (conf/hydra/default.yaml: `model.loss.u@0.1+seed@1`) as a directory name that
    is a plain Hydra value and a plain shell word on every file system: brackets, quotes and spaces left out,
    any other character but letters, digits and `._@+-` (`,` of a list, `~`, `:`, `*`, ...) becomes `-`, then
    `short_name`."""
    return short_name(NAME_CHARS.sub("-", DROPPED.sub("", override_dirname)))


def run_label(task: str | None, overrides: Iterable[str]) -> str:
    """The name of a run's row, in collect_results.py and in the HPARAMS column `run`: the task and the
    command-line overrides as typed (sorted, comma-separated; the run directory's name writes them
    `model.loss.u@0.1+tracker@particle`) other than LABEL_IGNORED and hydra.*, e.g.
    `nebp_plus model.loss.u=0.1,tracker=particle`. A boolean reads `true`/`false` however it was typed:
    Hydra's sweeper hands the jobs of `-m ... eval.fast=true` the value as `eval.fast=True`."""
    def key(override: str) -> str:
        return override.split("=", 1)[0].lstrip("+~")

    kept = sorted(BOOLEAN.sub(lambda m: m.group(0).lower(), o) for o in overrides
                  if key(o) not in LABEL_IGNORED and not key(o).startswith("hydra."))
    return " ".join([str(task), short_name(",".join(kept))] if kept else [str(task)])


def uses_bev_maps(networks: Mapping | None) -> bool:
    """Whether networks of this `model.networks` config read BEV maps: an encoder, and a network reading its shape
    or heat."""
    encoder = (networks or {}).get("encoder")
    if not encoder:
        return False
    read = {name for key, names in (("affinity", "features"), ("gnn", "features"), ("false_alarm", "inputs"))
            for name in ((networks.get(key) or {}).get(names) or ())}
    return bool(read & set(encoder.get("maps", ("shape", "heat"))))


def features_label(networks: Mapping | None, oracle: Mapping | None = None, bev_available: bool = True) -> str:
    """The coefficients and affinity features of a run from its `model.networks` config, e.g.
    `affinity[motion,box,shape,heat,bp]+false_alarm` (the proposed NEBP+), `false_alarm` (an ablation), `none`
    (BP), `oracle[false_alarm,affinity]`; NEBP's GNN counts as the affinity network."""
    if oracle:
        names = [name for name in ("false_alarm", "affinity") if oracle.get(name)]
        if oracle.get("false_alarm_auc") is not None and "false_alarm" in names:
            names[0] = f"false_alarm_auc={oracle['false_alarm_auc']}"
        return f"oracle[{','.join(names)}]"
    if not networks:
        return "none"
    encoder = networks.get("encoder") if bev_available else None
    maps = list((encoder or {}).get("maps", ("shape", "heat"))) if encoder is not None else []
    parts = []
    affinity = networks.get("affinity") or networks.get("gnn")
    if affinity:
        inputs = [name for name in AFFINITY_NAMES if name in affinity.get("features", ())
                  and (name not in ("shape", "heat") or name in maps)]
        parts.append(f"affinity[{','.join(inputs)}]")
    false_alarm = networks.get("false_alarm")
    if false_alarm:
        extra = [name for name in ("score", "class") if name in false_alarm.get("inputs", ())]
        if false_alarm.get("form", "coefficient") == "likelihood_ratio":
            extra.append("likelihood_ratio")
        parts.append(f"false_alarm[{','.join(extra)}]" if extra else "false_alarm")
    clutter = networks.get("clutter")
    if clutter:
        parts.append("clutter[cross]" if clutter.get("cross") else "clutter")
    if maps and encoder.get("statistics"):
        parts.append("encoder_statistics")
    if "heat" in maps and encoder.get("heat_class_aligned"):
        parts.append("heat_class_aligned")
    return "+".join(parts) or "none"


def axes(features: str, u: float | None, lr: float | None, tracker: Mapping, seed: int,
         tags: Iterable[str]) -> dict[str, Any]:
    """The leading columns of a run (None: not applicable, e.g. u of BP, particles of the Gaussian backend)."""
    backend = tracker.get("backend")
    particles = (tracker.get("params") or {}).get("num_particles") if backend == "particle" else None
    return {"features": features, "u": None if u is None else float(u), "lr": None if lr is None else float(lr),
            "backend": backend, "particles": None if particles is None else int(particles), "seed": int(seed),
            "tags": ",".join(str(tag) for tag in tags or ())}


def flatten(sections: Mapping[str, Any]) -> dict[str, Any]:
    """`{"tracker": {"params": {"gate_sigma": 5.0}}}` -> `{"tracker.params.gate_sigma": 5.0}`; null becomes
    "null", lists their text; keys starting with `_` (Hydra's `_target_`) are left out."""
    flat: dict[str, Any] = {}

    def walk(prefix: str, node: Any) -> None:
        if isinstance(node, Mapping):
            for key, value in node.items():
                if not str(key).startswith("_"):
                    walk(f"{prefix}.{key}" if prefix else str(key), value)
        elif isinstance(node, (int, float, str, bool)) or node is None:
            flat[prefix] = "null" if node is None else node
        else:
            flat[prefix] = str(node)

    walk("", sections)
    return flat


@functools.cache
def config_columns() -> dict[str, Any]:
    """Every flattened key of the package's config files of CONFIG_GROUPS (conf/model/*.yaml as model.*,
    conf/tracker/output_policy/default.yaml as tracker.output_policy.*, ...) -> an example value of it (None
    where every file leaves it null or interpolated): the columns any run of train.py or eval.py may have."""
    from omegaconf import OmegaConf

    from nebp_lightning.configs import config_dir

    conf = config_dir()
    columns: dict[str, Any] = {}
    for group in CONFIG_GROUPS:
        for path in sorted((conf / group).rglob("*.yaml")):
            node = OmegaConf.to_container(OmegaConf.load(path), resolve=False) or {}
            node.pop("defaults", None)
            prefix = ".".join((group, *path.parent.relative_to(conf / group).parts))
            for name, value in flatten({prefix: node}).items():
                known = not (isinstance(value, str) and (value in ("null", "???") or "${" in value))
                if known or name not in columns:
                    columns[name] = value if known else columns.get(name)
    return columns


def columns(hparams: Mapping[str, Any]) -> list[str]:
    """The HPARAMS schema every run writes: LEADING, then the config columns and this run's own, by name."""
    return [*LEADING, *sorted((set(config_columns()) | set(hparams)) - set(LEADING))]


def summaries(hparams: Mapping[str, Any]) -> list:
    """The three HPARAMS summaries of one run (experiment, session start, session end) of `hparams`, whose
    experiment lists `columns(hparams)` (built as torch.utils.tensorboard.summary.hparams does, without
    TensorFlow)."""
    import time

    from tensorboard.compat.proto.summary_pb2 import Summary, SummaryMetadata
    from tensorboard.plugins.hparams import api_pb2, metadata, plugin_data_pb2

    def summary(tag: str, **content: Any) -> Summary:
        data = plugin_data_pb2.HParamsPluginData(version=metadata.PLUGIN_DATA_VERSION, **content)
        plugin = SummaryMetadata.PluginData(plugin_name=metadata.PLUGIN_NAME, content=data.SerializeToString())
        return Summary(value=[Summary.Value(tag=tag, metadata=SummaryMetadata(plugin_data=plugin))])

    def data_type(name: str) -> int:
        value = hparams.get(name, config_columns().get(name))
        if name in _STRING_AXES or isinstance(value, str):
            return api_pb2.DATA_TYPE_STRING
        return api_pb2.DATA_TYPE_BOOL if isinstance(value, bool) else api_pb2.DATA_TYPE_FLOAT64

    experiment = api_pb2.Experiment(
        hparam_infos=[api_pb2.HParamInfo(name=name, type=data_type(name), differs=name in LEADING)
                      for name in columns(hparams)],
        metric_infos=[api_pb2.MetricInfo(name=api_pb2.MetricName(tag=tag)) for tag in METRIC_TAGS])
    start = plugin_data_pb2.SessionStartInfo(start_time_secs=time.time())
    for name, value in hparams.items():
        if isinstance(value, bool):
            start.hparams[name].bool_value = value
        elif isinstance(value, (int, float)):
            start.hparams[name].number_value = value
        elif value is not None:
            start.hparams[name].string_value = str(value)
    end = plugin_data_pb2.SessionEndInfo(status=api_pb2.STATUS_SUCCESS, end_time_secs=time.time())
    return [summary(metadata.EXPERIMENT_TAG, experiment=experiment),
            summary(metadata.SESSION_START_INFO_TAG, session_start_info=start),
            summary(metadata.SESSION_END_INFO_TAG, session_end_info=end)]


def log_run(loggers: Iterable, hparams: Mapping[str, Any], metrics: Mapping[str, float], step: int = 0) -> None:
    """Log a run's metrics (scalars named as `METRIC_TAGS`) and hyper-parameters to each Lightning logger: a
    TensorBoard logger gets the HPARAMS summaries (`summaries`), any other its own log_hyperparams."""
    from lightning.pytorch.loggers import TensorBoardLogger

    for logger in loggers:
        logger.log_metrics(dict(metrics), step=step)
        logger.log_hyperparams(dict(hparams))  # kept for the logger's hparams.yaml / CSV file
        if isinstance(logger, TensorBoardLogger):
            writer = logger.experiment._get_file_writer()
            for summary in summaries(hparams):
                writer.add_summary(summary, step)
            writer.flush()
