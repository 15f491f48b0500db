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
in a run (`${hydra:runtime.output_dir}`) are not checked.
"""

from __future__ import annotations

import difflib
import math
import re
import types
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import PurePath
from typing import (
    Any,
    ForwardRef,
    Literal,
    TypeVar,
    Union,
    get_args,
    get_origin,
    get_type_hints,
)

from omegaconf import DictConfig, ListConfig, OmegaConf

from nebp_lightning.errors import ConfigError
from nebp_lightning.signatures import class_parameters, module_constant

UNSET = object()  # a value not checked: ??? or an interpolation that resolves only in a run

# ------------------------------------------------------------------------------------------------------------
# Types and ranges


@dataclass(frozen=True)
class Limit:
    """The range of a number: low / high bounds, each closed unless *_open; note explains a special value."""

    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    note: str = ""

    def holds(self, value: float) -> bool:
        if isinstance(value, float) and math.isnan(value):
            return False
        if self.low is not None and (value <= self.low if self.low_open else value < self.low):
            return False
        return self.high is None or (value < self.high if self.high_open else value <= self.high)

    def __str__(self) -> str:
        if self.low is not None and self.high is not None:
            left, right = "(" if self.low_open else "[", ")" if self.high_open else "]"
            text = f"in {left}{_number(self.low)}, {_number(self.high)}{right}"
        elif self.low is not None:
            text = ("positive" if self.low == 0 else f"above {_number(self.low)}") if self.low_open else \
                ("non-negative" if self.low == 0 else f"at least {_number(self.low)}")
        else:
            text = f"below {_number(self.high)}" if self.high_open else f"at most {_number(self.high)}"
        return f"{text} ({self.note})" if self.note else text


POSITIVE = Limit(0, low_open=True)
NON_NEGATIVE = Limit(0)
AT_LEAST_ONE = Limit(1)
UNIT = Limit(0, 1)


def limited(default: Any, limit: Limit) -> Any:
    """A dataclass field with a range."""
    return field(default=default, metadata={"limit": limit})


def accepts(annotation: Any, value: Any) -> bool:
    """Whether a config value (plain: None, bool, int, float, str, list, dict) fits a type annotation. Numbers
    pass for float, integral numbers for int; a class other than the builtins takes what a config can give
    for it (a node with `_target_`); an annotation this does not know (a forward reference) takes anything."""
    if annotation is Any or isinstance(annotation, (TypeVar, ForwardRef, str)):
        return True
    if annotation is None or annotation is type(None):
        return value is None
    origin, args = get_origin(annotation), get_args(annotation)
    if origin in (Union, types.UnionType):
        return any(accepts(arg, value) for arg in args)
    if origin is Literal:
        return any(value == choice and type(value) is type(choice) for choice in args)
    if annotation is bool:
        return isinstance(value, bool)
    if annotation is int:
        return _is_number(value) and math.isfinite(value) and float(value).is_integer()
    if annotation is float:
        return _is_number(value)
    if annotation is str:
        return isinstance(value, str)
    container = origin or annotation
    if isinstance(container, type) and issubclass(container, PurePath):
        return isinstance(value, str)
    if container in (list, tuple, set, frozenset, Sequence, Iterable):
        if not isinstance(value, (list, tuple)):
            return False
        if container is tuple and args and args[-1] is not Ellipsis:
            return len(value) == len(args) and all(accepts(a, v) for a, v in zip(args, value))
        return not args or all(accepts(args[0], v) for v in value)
    if container in (dict, Mapping):
        return isinstance(value, dict) and (len(args) < 2 or all(accepts(args[1], v) for v in value.values()))
    if container is Callable:
        return isinstance(value, dict) and "_target_" in value
    if isinstance(annotation, type):
        return isinstance(value, annotation) or (isinstance(value, dict) and "_target_" in value)
    return True


def list_choices(annotation: Any) -> tuple | None:
    """The allowed elements of a list of Literal values (`Sequence[Literal['a', 'b']]`, or null), else None."""
    origin, args = get_origin(annotation), get_args(annotation)
    if origin in (Union, types.UnionType):
        return next((choices for arg in args if (choices := list_choices(arg)) is not None), None)
    if origin in (list, tuple, Sequence, Iterable) and args and get_origin(args[0]) is Literal:
        return get_args(args[0])
    return None


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


_PLURAL = {bool: "booleans", int: "integers", float: "numbers", str: "strings"}


def describe(annotation: Any) -> str:
    """What an annotation allows, in words: 'an integer or null', "one of 'a', 'b'"."""
    if annotation is None or annotation is type(None):
        return "null"
    origin, args = get_origin(annotation), get_args(annotation)
    if origin in (Union, types.UnionType):
        parts = [describe(arg) for arg in args if arg is not type(None)]
        return " or ".join(dict.fromkeys(parts + (["null"] if type(None) in args else [])))
    if origin is Literal:
        return "one of " + ", ".join(show(choice) for choice in args)
    words = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}
    if annotation in words:
        return words[annotation]
    container = origin or annotation
    if isinstance(container, type) and issubclass(container, PurePath):
        return "a path"
    if container in (list, tuple, set, frozenset, Sequence, Iterable):
        if container is tuple and args and args[-1] is not Ellipsis:
            return f"a list of {len(args)} values"
        if args and get_origin(args[0]) is Literal:
            return "a list of " + ", ".join(show(choice) for choice in get_args(args[0]))
        return f"a list of {_PLURAL.get(args[0], 'values')}" if args else "a list"
    if container in (dict, Mapping):
        return "a mapping"
    if container is Callable:
        return "a component (a node with _target_)"
    if isinstance(annotation, type):
        return f"a {annotation.__name__} (a node with _target_)"
    return "any value"


def show(value: Any) -> str:
    """A config value as it is typed on the command line."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, str):
        return repr(value) if value == "" or any(c in value for c in " ,=[]{}") else value
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(show(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ",".join(f"{k}:{show(v)}" for k, v in value.items()) + "}"
    return repr(value) if isinstance(value, float) else str(value)


def _number(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else str(value)


# ------------------------------------------------------------------------------------------------------------
# Nodes

@dataclass(frozen=True)
class Context:
    """The config being checked: its plain values and the command (train or eval)."""

    root: dict
    command: str


NodeOf = Callable[[dict, Context], "Node | None"]  # (the node's value, the config) -> what the node accepts


@dataclass(frozen=True)
class Setting:
    """One key: its type, its range, and for a mapping value what that mapping accepts."""

    annotation: Any = Any
    limit: Limit | None = None
    node: NodeOf | None = None


@dataclass(frozen=True)
class Node:
    """What a config mapping accepts. `reader` names the class that reads it (for messages); `extra`: the
    setting of any key not in `settings` (a mapping of names, e.g. callbacks), None: such a key is refused;
    `open`: any other key passes unchecked (a constructor's **kwargs); `check(values, path, ctx)`: the
    reader's own checks across keys, run after every key passed."""

    reader: str
    settings: dict[str, Setting]
    extra: Setting | None = None
    open: bool = False
    check: Callable[[dict, str, Context], None] | None = None
    keys: tuple[str, ...] | None = None  # the names `extra` takes (None: any)


def dataclass_settings(cls: type, optional: bool = False) -> dict[str, Setting]:
    """The fields of a dataclass as settings (`optional`: each may also be null), with their `limited` ranges."""
    hints = get_type_hints(cls)
    return {f.name: Setting(hints[f.name] | None if optional else hints[f.name], f.metadata.get("limit"))
            for f in fields(cls)}


def renamed(error: ConfigError, prefix: str, path: str, values: Mapping) -> ConfigError:
    """A class's own ConfigError named by the config key: ('ClassParams.detection_prob must lie in (0, 1],
    got 2', 'ClassParams', 'tracker.params') -> 'tracker.params.detection_prob=2: must lie in (0, 1]'."""
    text = str(error)
    match = re.match(rf"{re.escape(prefix)}\.(\w+):? (.*)", text, re.DOTALL)
    if match and match.group(1) in values:
        problem = re.sub(r"^\([^)]*\) ", "", re.sub(r",? got [^,;()]+$", "", match.group(2)))
        return ConfigError(f"{path}.{match.group(1)}={show(values[match.group(1)])}: {problem}")
    return ConfigError(f"{path}: {text.removeprefix(prefix + ': ')}")


def built_by(cls: type, prefix: str) -> Callable[[dict, str, Context], None]:
    """A node check that builds `cls` from the node's values (null ones left to the defaults); its
    ConfigError `renamed` to the key."""

    def check(values: dict, path: str, ctx: Context) -> None:
        given = {k: v for k, v in values.items() if v is not UNSET and v is not None}
        try:
            cls(**given)
        except ConfigError as error:
            raise renamed(error, prefix, path, given) from None

    return check


def target_node(reader_settings: Mapping[str, Setting] | None = None, omit: tuple[str, ...] = ()) -> NodeOf:
    """The node of a `_target_` config: the target's keyword arguments (less `omit`, which the code passes
    itself), refined by `reader_settings` (ranges, nested nodes)."""

    def node(value: dict, ctx: Context) -> Node | None:
        target = value.get("_target_")
        if not isinstance(target, str):
            return None
        parameters = class_parameters(target)
        if parameters is None:
            return None
        settings = {name: Setting(annotation) for name, annotation in parameters.annotations.items()
                    if name not in omit}
        settings.update({k: v for k, v in (reader_settings or {}).items() if k in settings or parameters.open})
        return Node(target, {**HYDRA_KEYS, **settings}, open=parameters.open)

    return node


def component_node(value: dict, ctx: Context) -> Node | None:
    """A component of the networks (model.networks and every `_target_` node below it): its class's arguments
    less the keyword-only ones, which the networks pass it at run time (`nebp_lightning.nn.base`); an argument
    holding a `_target_` node is a component in turn. A `_target_` that names no class is an error."""
    target = value.get("_target_")
    if not isinstance(target, str):
        return None
    parameters = class_parameters(target)
    if parameters is None:
        def no_class(values: dict, path: str, ctx: Context) -> None:
            raise ConfigError(f"{path}._target_={show(target)}: no such class (a module path and a class name, "
                              f"e.g. nebp_lightning.nn.nebp_plus.NebpPlusNetworks)")
        return Node(target, {}, open=True, check=no_class)
    settings = {name: Setting(annotation, node=component_node) for name, annotation in parameters.annotations.items()
                if name not in parameters.run_time}
    return Node(target, {**HYDRA_KEYS, **settings}, open=parameters.open)


HYDRA_KEYS = {"_target_": Setting(str), "_partial_": Setting(bool), "_recursive_": Setting(bool),
              "_convert_": Setting(Literal["none", "partial", "object", "all"]), "_args_": Setting(list)}


# ------------------------------------------------------------------------------------------------------------
# The groups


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


# ------------------------------------------------------------------------------------------------------------
# The check


def plain(node: Any) -> Any:
    """A composed config as plain values, each interpolation resolved where it can be before the run; UNSET
    for ???, for one that does not resolve, and for one of Hydra's run (`${hydra:runtime.output_dir}`: known
    only in the run, and in a process that ran a job before, left from that job)."""
    if not isinstance(node, (DictConfig, ListConfig)):
        return node
    raw = OmegaConf.to_container(node, resolve=False)
    keys = list(node) if isinstance(node, DictConfig) else range(len(node))
    out = [None] * len(node) if isinstance(node, ListConfig) else {}
    for key in keys:
        if OmegaConf.is_missing(node, key) or (isinstance(raw[key], str) and "${hydra:" in raw[key]):
            out[key] = UNSET
            continue
        try:
            out[key] = plain(node[key])
        except Exception:  # an interpolation that does not resolve
            out[key] = UNSET
    return out


def check_config(cfg: Any, command: str) -> None:
    """Check a composed `train` / `eval` config (DictConfig or plain mapping) against what its groups accept;
    the first problem is a ConfigError naming the key, the value and what is allowed."""
    root = plain(cfg) if isinstance(cfg, DictConfig) else dict(cfg)
    root.pop("hydra", None)
    check_node(root, root_node(command), "", Context(root, command))


def check_node(values: dict, node: Node, path: str, ctx: Context) -> None:
    for key, value in values.items():
        key_path = f"{path}.{key}" if path else str(key)
        setting = node.settings.get(key)
        if setting is None and node.extra is not None and (node.keys is None or key in node.keys):
            setting = node.extra
        if setting is None:
            if node.open:
                continue
            raise ConfigError(unknown_key(key_path, value, node, ctx))
        check_value(value, setting, key_path, ctx)
    if node.check is not None:
        node.check(values, path, ctx)


def check_value(value: Any, setting: Setting, path: str, ctx: Context) -> None:
    if value is UNSET:
        return
    if setting.node is not None and isinstance(value, dict):
        child = setting.node(value, ctx)
        if child is not None:
            check_node(value, child, path, ctx)
            return
    if not accepts(setting.annotation, value):
        choices = list_choices(setting.annotation)
        wrong = [v for v in value if v not in choices] if choices and isinstance(value, list) else []
        if wrong:
            close = difflib.get_close_matches(str(wrong[0]), [str(c) for c in choices], n=1, cutoff=0.6)
            raise ConfigError(f"{path}={show(value)}: {show(wrong[0])} is not one of {', '.join(map(show, choices))}"
                              + (f"; did you mean {close[0]}?" if close else ""))
        allowed = describe(setting.annotation) + (f" that is {setting.limit}" if setting.limit else "")
        hint = f" (a string is quoted: {path}='{show(value)}')" if accepts(setting.annotation, "x") and \
            isinstance(value, (int, float)) else ""
        raise ConfigError(f"{path}={show(value)}: expected {allowed}{hint}")
    if setting.limit is not None and _is_number(value) and not setting.limit.holds(value):
        raise ConfigError(f"{path}={show(value)}: must be {setting.limit}")


def known_keys(ctx: Context) -> list[str]:
    """Every key path the config's nodes accept (for the closest key of a typo in another group)."""
    out: list[str] = []

    def walk(values: dict, node: Node, path: str) -> None:
        for key, setting in node.settings.items():
            key_path = f"{path}.{key}" if path else key
            out.append(key_path)
            value = values.get(key)
            if setting.node is not None and isinstance(value, dict):
                child = setting.node(value, ctx)
                if child is not None:
                    walk(value, child, key_path)

    walk(ctx.root, root_node(ctx.command), "")
    return out


def unknown_key(path: str, value: Any, node: Node, ctx: Context, rest: str = "") -> str:
    """'trainer.max_epoch=3: unknown key; did you mean trainer.max_epochs?' (else a key of that name in another
    group, else the keys the node takes). `rest`: what the typed key holds below the unknown one
    ('.gate_sigma' of tracker.paramz.gate_sigma)."""
    parent, _, key = path.rpartition(".")
    known = sorted(node.settings) if node.keys is None else list(node.keys)
    close = difflib.get_close_matches(str(key), known, n=1, cutoff=0.6)
    head = path + rest if value is UNSET or isinstance(value, dict) else f"{path}{rest}={show(value)}"
    if close:
        return f"{head}: unknown key; did you mean {parent + '.' if parent else ''}{close[0]}{rest}?"
    elsewhere = [k for k in known_keys(ctx) if k.rpartition(".")[2] == key]
    if elsewhere:
        return f"{head}: unknown key of {parent or 'the top level'}; did you mean {elsewhere[0]}{rest}?"
    listed = ", ".join(k for k in known if not k.startswith("_"))
    return f"{head}: unknown key; {parent or 'the top level'} ({node.reader}) takes {listed}"


def node_at(ctx: Context, path: str) -> Node | None:
    """The node of the mapping at `path` ('data.synthetic'), None where no node declares it."""
    node, values = root_node(ctx.command), ctx.root
    for key in [k for k in path.split(".") if k]:
        setting = node.settings.get(key) or (node.extra if node.keys is None or key in node.keys else None)
        if setting is None or setting.node is None:
            return None
        value = values.get(key) if isinstance(values, dict) else None
        values = value if isinstance(value, dict) else {}
        node = setting.node(values, ctx)
        if node is None:
            return None
    return node
