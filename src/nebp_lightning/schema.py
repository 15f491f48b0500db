"""What every config group accepts, and the check of a composed config against it.

`check_config(cfg, command)` walks a composed `train` or `eval` config; a wrong type, a value out of range or
an unknown key is a ConfigError naming the key, the value and what is allowed (the closest known key for a
typo), raised before any data is read (`nebp_lightning.preflight` runs it on the command line before Hydra
starts the run).

Each group's keys are declared once, by the class that reads them: `data` by the data module's constructor,
`data.synthetic` by `SyntheticConfig`, `tracker.params` / `tracker.classes.<class>` / `tracker.scale` by
`ClassParams`, `tracker.output_policy` by `OutputPolicy`, `input_stage` by `ClassInputStage`, `model` by its
`_target_`, `model.networks` and each of its components by the constructor of its `_target_` (less the
keyword-only arguments, which the networks pass at run time), `model.loss` by the module's `LOSS_DEFAULTS`,
`model.optimizer`, `model.scheduler`, `trainer`, `callbacks.*` and `logger.*` by their `_target_`
(`nebp_lightning.signatures`).
The dataclasses below declare what no class does: `eval.*`, `paths`, the top-level keys and
`model.init_bias`. Ranges come from the classes' own checks (a dataclass is built from the node and its
ConfigError renamed to the key) or from a `Limit` declared here. `???` and interpolations that only resolve
in a run (`${hydra:runtime.output_dir}`) are not checked. The nodes and the walk that checks a config against
them are `nebp_lightning.schema_nodes`, the types and ranges of values `nebp_lightning.schema_values`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any, Literal

from omegaconf import DictConfig

from nebp_lightning.errors import ConfigError
from nebp_lightning.schema_nodes import (UNSET, Context, Node, NodeOf, Setting, built_by, check_node, component_node,
                                         dataclass_settings, known_keys, node_at, plain, renamed, target_node,
                                         unknown_key)
from nebp_lightning.schema_values import AT_LEAST_ONE, NON_NEGATIVE, POSITIVE, UNIT, Limit, limited, show
from nebp_lightning.signatures import class_parameters, module_constant

__all__ = ["UNSET", "Context", "check_config", "context", "known_keys", "node_at", "plain", "root_node", "unknown_key"]


@dataclass
class RunSettings:
    """The top-level keys of train.py and eval.py.

    task_name: names the run directory (<paths.root>/<task_name>/...) and the run's row. tags: labels of the run.
    seed: every random stream of the run. ckpt_path: train.py resumes from it, eval.py tracks with it.
    torch_threads: torch's intra-op threads (null or 0: torch's default). progress: progress bars and lines.
    """

    task_name: str = "train"
    tags: list[str] | None = None
    seed: int = limited(0, NON_NEGATIVE)
    ckpt_path: str | None = None
    torch_threads: int | None = limited(1, NON_NEGATIVE)
    progress: bool = True


@dataclass
class TrainSettings(RunSettings):
    """train.py's own top-level keys. final_validation: validate the selected checkpoint after fit."""

    final_validation: bool = True


@dataclass
class EvalRunSettings(RunSettings):
    """eval.py's own top-level keys. verbose_devkit: the devkit's own output."""

    verbose_devkit: bool = False


@dataclass
class TrainEvalSettings:
    """train.py's eval.*. fast: validate with the fast devkit-exact evaluator (eval/fast.py)."""

    fast: bool = True


@dataclass
class EvalSettings:
    """eval.py's eval.* (conf/eval.yaml).

    fast: the fast devkit-exact evaluator instead of the devkit's TrackingEval. processes: the split's scenes
    tracked in this many forked CPU processes. scene_batch: scenes stepping together as one BP program, or
    auto. reuse_inputs: runs in one process share the estimate and the frames. affinity: false tracks a
    checkpoint without its affinity term. device: cpu, cuda, cuda:N or auto. evaluate: false writes the
    submission without evaluating it. render_curves: the devkit's per-class curves as OUT/plots/*.png.
    meta: the submission's modality flags.
    """

    fast: bool = False
    processes: int = limited(1, AT_LEAST_ONE)
    scene_batch: int | Literal["auto"] = limited("auto", AT_LEAST_ONE)
    reuse_inputs: bool = False
    affinity: bool = True
    device: str = "cpu"
    evaluate: bool = True
    render_curves: bool = False
    meta: dict | None = None


@dataclass
class PathsSettings:
    """paths.*: root, under which every run and sweep directory lies; run_root, that of this kind of run
    (root, or root/debug for a debug config); root_dir, the working directory the run was started in;
    output_dir, the run directory."""

    root: str = "outputs"
    run_root: str = "outputs"
    root_dir: str = "."
    output_dir: str = "."


@dataclass
class InitBiasSettings:
    """model.init_bias.*: the output biases the networks start from (near plain BP)."""

    affinity: float = -3.0
    false_alarm: float = 3.0


LOSS_LIMITS = {"u": UNIT, "clutter_reference_points": AT_LEAST_ONE}  # u: paper Sec. III-D; the others: weights


def loss_node(value: dict, ctx: Context) -> Node:
    """model.loss.*: the keys NebpPlusModule reads (its LOSS_DEFAULTS): u, the weight of L_F2 in [0, 1], the
    loss weights (non-negative), L_C's reference points per class and frame."""
    defaults = module_constant("nebp_lightning.lit.objective", "LOSS_DEFAULTS") or {}
    return Node("model.loss (NebpPlusModule's LOSS_DEFAULTS)", {
        name: Setting(int if isinstance(default, int) else float, LOSS_LIMITS.get(name, NON_NEGATIVE))
        for name, default in defaults.items()})


def _dataclass_node(cls: type, reader: str | None = None) -> NodeOf:
    return lambda value, ctx: Node(reader or cls.__name__, dataclass_settings(cls))


def synthetic_node(value: dict, ctx: Context) -> Node:
    from nebp_lightning.data.synthetic.config import SyntheticConfig

    return Node("SyntheticConfig", dataclass_settings(SyntheticConfig),
                check=built_by(SyntheticConfig, "SyntheticConfig"))


DATA_KINDS = ("synthetic", "nuscenes")


def data_node(value: dict, ctx: Context) -> Node | None:
    """data.*: the keyword arguments of the data module (`make_datamodule` passes the node to it)."""
    parameters = class_parameters("nebp_lightning.data.datamodule.SceneWindowDataModule")
    settings = {name: Setting(annotation) for name, annotation in parameters.annotations.items()}
    settings.update(kind=Setting(Literal[DATA_KINDS] | None), roi_half_width=Setting(float, POSITIVE),
                    window_length=Setting(int | None, Limit(0, note="0 or null: whole scenes")),
                    num_workers=Setting(int, NON_NEGATIVE), seed=Setting(int, NON_NEGATIVE),
                    synthetic=Setting(dict | None, node=synthetic_node))
    return Node("the data module (SceneWindowDataModule)", settings)


def _class_params_settings() -> dict[str, Setting]:
    from nebp_lightning.bp.params import ClassParams

    return dataclass_settings(ClassParams, optional=True)


def class_params_node(value: dict, ctx: Context) -> Node:
    return Node("ClassParams", _class_params_settings())


def scale_node(value: dict, ctx: Context) -> Node:
    from nebp_lightning.bp.params import scalable_fields

    return Node("tracker.scale (a factor per ClassParams field)",
                {name: Setting(float | None, POSITIVE) for name in sorted(scalable_fields())})


def output_policy_node(value: dict, ctx: Context) -> Node:
    from nebp_lightning.eval.output_policy import OutputPolicy

    return Node("OutputPolicy", dataclass_settings(OutputPolicy, optional=True),
                check=built_by(OutputPolicy, "output_policy"))


def check_tracker(values: dict, path: str, ctx: Context) -> None:
    """Every class's parameters as the tracker builds them (tracker.params under tracker.classes.<class>);
    a setting the backend does not read (unless a checkpoint's backend decides it: eval.py ckpt_path=...)."""
    from nebp_lightning.bp.params import ClassParams
    from nebp_lightning.tracking import check_backend_params

    params = {k: v for k, v in (values.get("params") or {}).items() if v is not None and v is not UNSET}
    for name, per_class in {"": {}, **(values.get("classes") or {})}.items():
        own = {k: v for k, v in (per_class or {}).items() if v is not None and v is not UNSET}
        try:
            ClassParams(**{**params, **own})
        except ConfigError as error:
            match = re.match(r"ClassParams\.(\w+)", str(error))
            where = f"{path}.classes.{name}" if match and match.group(1) in own else f"{path}.params"
            raise renamed(error, "ClassParams", where, {**params, **own}) from None
    if not (ctx.command == "eval" and ctx.root.get("ckpt_path")):  # else the checkpoint's backend may read it
        check_backend_params(values)


def tracker_node(value: dict, ctx: Context) -> Node:
    from nebp_lightning.bp.models import MOTION_MODELS
    from nebp_lightning.data.classes import TRACKING_CLASSES
    from nebp_lightning.tracking import BACKENDS

    return Node("the tracker config (conf/tracker/base.yaml)", {
        "backend": Setting(Literal[BACKENDS]),
        "motion_model": Setting(Literal[tuple(MOTION_MODELS)]),
        "params_file": Setting(str | None),
        "estimate": Setting(bool),
        "estimate_outliers": Setting(bool),
        "params": Setting(dict, node=class_params_node),
        "classes": Setting(dict | None, node=lambda v, r: Node(
            "tracker.classes (a tracking class -> ClassParams)", {}, Setting(dict | None, node=class_params_node),
            keys=tuple(TRACKING_CLASSES))),
        "scale": Setting(dict | None, node=scale_node),
        "output_policy": Setting(dict | None, node=output_policy_node),
    }, check=check_tracker)


def input_stage_node(value: dict, ctx: Context) -> Node:
    from nebp_lightning.data.classes import TRACKING_CLASSES
    from nebp_lightning.data.input_stage import ClassInputStage

    per_class = Node("ClassInputStage", dataclass_settings(ClassInputStage, optional=True),
                     check=built_by(ClassInputStage, "input_stage"))
    return Node("the input stage (conf/input_stage/default.yaml)", {
        "enabled": Setting(bool), "estimate": Setting(bool), "true_detection_cost": Setting(float, POSITIVE),
        "cross_class": Setting(bool), **per_class.settings,
        "classes": Setting(dict | None, node=lambda v, r: Node(
            "input_stage.classes (a tracking class -> ClassInputStage)", {},
            Setting(dict | None, node=lambda v, r: per_class), keys=tuple(TRACKING_CLASSES))),
    }, check=lambda values, path, ctx: per_class.check(
        {k: v for k, v in values.items() if k in per_class.settings}, path, ctx))


MODEL_INJECTED = ("tracker", "class_params", "bev_available", "fast_eval", "input_stage", "shape_channels",
                  "heat_channels", "heat_layout")  # passed by cli.build_training, not by the config
OPTIMIZER_SETTINGS = {"lr": Setting(float, POSITIVE), "weight_decay": Setting(float, NON_NEGATIVE),
                      "eps": Setting(float, POSITIVE)}


def model_node(value: dict, ctx: Context) -> Node | None:
    return target_node({
        "networks": Setting(dict, node=component_node),
        "loss": Setting(dict | None, node=loss_node),
        "init_bias": Setting(dict | None, node=_dataclass_node(InitBiasSettings, "model.init_bias")),
        "optimizer": Setting(dict | None, node=target_node(OPTIMIZER_SETTINGS, omit=("params",))),
        "scheduler": Setting(dict | None, node=target_node(omit=("optimizer",))),
        "seed": Setting(int, NON_NEGATIVE),
    }, omit=MODEL_INJECTED)(value, ctx)


TRAINER_SETTINGS = {
    "max_epochs": Setting(int | None, Limit(-1, note="-1: no limit")),
    "min_epochs": Setting(int | None, NON_NEGATIVE),
    "max_steps": Setting(int, Limit(-1, note="-1: no limit")),
    "devices": Setting(list[int] | str | int),
    "num_nodes": Setting(int, AT_LEAST_ONE),
    "limit_train_batches": Setting(int | float | None, NON_NEGATIVE),
    "limit_val_batches": Setting(int | float | None, NON_NEGATIVE),
    "overfit_batches": Setting(int | float, NON_NEGATIVE),
    "check_val_every_n_epoch": Setting(int | None, AT_LEAST_ONE),
    "num_sanity_val_steps": Setting(int | None, Limit(-1, note="-1: every batch")),
    "log_every_n_steps": Setting(int | None, NON_NEGATIVE),
    "accumulate_grad_batches": Setting(int, AT_LEAST_ONE),
    "gradient_clip_val": Setting(int | float | None, NON_NEGATIVE),
    "strategy": Setting(Any, node=target_node()),
}


def trainer_node(value: dict, ctx: Context) -> Node | None:
    """trainer.*: lightning.Trainer's arguments (less callbacks and logger, which train.py passes)."""
    node = target_node(TRAINER_SETTINGS, omit=("callbacks", "logger"))(value, ctx)
    if node is None:
        return None

    def check(values: dict, path: str, ctx: Context) -> None:
        from nebp_lightning.device import check_trainer_device

        devices = values.get("devices")
        if isinstance(devices, str) and not re.fullmatch(r"auto|-1|\d+(,\s*\d+)*,?", devices.strip()):
            raise ConfigError(f"{path}.devices={show(devices)}: expected a count, a list of device indices, "
                              f"'0,1' or auto")
        check_trainer_device(values)

    return Node(node.reader, node.settings, open=node.open, check=check)


def targets_node(reader: str) -> NodeOf:
    """callbacks / logger: a name -> a `_target_` node (or null: switched off)."""
    return lambda value, ctx: Node(reader, {}, Setting(dict | None, node=target_node()))


def eval_node(value: dict, ctx: Context) -> Node:
    from nebp_lightning.eval.submission import DEFAULT_META

    settings = dataclass_settings(EvalSettings)
    settings["meta"] = Setting(dict | None, node=lambda v, r: Node(
        "eval.meta (the submission's modality flags)", {name: Setting(bool) for name in DEFAULT_META}))

    def check(values: dict, path: str, ctx: Context) -> None:
        from nebp_lightning.device import resolve_device
        from nebp_lightning.tracking import check_scene_batch

        if values.get("device", UNSET) is not UNSET:
            resolve_device(values["device"], f"{path}.device")
        if values.get("scene_batch", UNSET) is not UNSET:
            check_scene_batch(values["scene_batch"], bool(ctx.root.get("ckpt_path") or ctx.root.get("oracle")),
                              (ctx.root.get("tracker") or {}).get("backend"))

    return Node("eval.py's eval settings", settings, check=check)


def oracle_node(value: dict, ctx: Context) -> Node:
    parameters = class_parameters("nebp_lightning.oracle.OracleEnhancer")
    return Node("OracleEnhancer", {name: Setting(annotation) for name, annotation in parameters.annotations.items()
                                   if name not in ("tracker", "seed")} | {"affinity_value": Setting(float, POSITIVE)})


def root_node(command: str) -> Node:
    """What the composed config of `train` or `eval` accepts at its top level."""
    run = TrainSettings if command == "train" else EvalRunSettings
    settings = dataclass_settings(run)
    settings.update(
        data=Setting(dict, node=data_node),
        input_stage=Setting(dict | None, node=input_stage_node),
        tracker=Setting(dict, node=tracker_node),
        model=Setting(dict | None, node=model_node),
        logger=Setting(dict | None, node=targets_node("logger (a name -> a logger)")),
        paths=Setting(dict, node=_dataclass_node(PathsSettings, "paths")),
        oracle=Setting(dict | None, node=oracle_node),
        eval=Setting(dict, node=_dataclass_node(TrainEvalSettings, "train.py's eval settings") if command == "train"
                     else eval_node),
    )
    # eval.py ignores trainer and callbacks, which a training experiment may set (nebp_plus_heldout)
    settings.update(trainer=Setting(dict if command == "train" else dict | None, node=trainer_node),
                    callbacks=Setting(dict | None, node=targets_node("callbacks (a name -> a callback)")))
    return Node(f"{command}.py's config", settings)


def context(root: dict, command: str) -> Context:
    """The Context of a `train` / `eval` config's plain values."""
    return Context(root, command, root_node(command))


def check_config(cfg: Any, command: str) -> None:
    """Check a composed `train` / `eval` config (DictConfig or plain mapping) against what its groups accept;
    the first problem is a ConfigError naming the key, the value and what is allowed."""
    root = plain(cfg) if isinstance(cfg, DictConfig) else dict(cfg)
    root.pop("hydra", None)
    check_node(root, root_node(command), "", context(root, command))
