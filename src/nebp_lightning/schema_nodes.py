"""The nodes of the config check (`nebp_lightning.schema`): what a config mapping accepts (`Node`, `Setting`), the
node of a `_target_` config and of a networks component, and the walk that checks a config against its nodes,
naming the closest known key of a typo."""

from __future__ import annotations

import difflib
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields
from typing import Any, Literal, get_type_hints

from omegaconf import DictConfig, ListConfig, OmegaConf

from nebp_lightning.errors import ConfigError
from nebp_lightning.schema_values import Limit, accepts, describe, list_choices, show, _is_number
from nebp_lightning.signatures import class_parameters

UNSET = object()  # a value not checked: ??? or an interpolation that resolves only in a run


@dataclass(frozen=True)
class Context:
    """The config being checked: its plain values, the command (train or eval) and what its top level accepts."""

    root: dict
    command: str
    node: Node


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

    walk(ctx.root, ctx.node, "")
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
    node, values = ctx.node, ctx.root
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
