"""Component factories and their `_target_` configs.

`model.networks` is a `_partial_: true` config: `hydra.utils.instantiate` makes a factory of it (a
`functools.partial` of the networks' class whose components are such partials themselves), which `NebpPlusModule`
calls with the values only the data gives (`nn.base`). `config_of` is the inverse: the config that makes a
factory, which a checkpoint records so that the module is rebuilt from the checkpoint alone.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import Any, Callable, Mapping


def build(config: Mapping[str, Any]) -> Any:
    """What a `_target_` config makes (a factory for a `_partial_: true` one), its lists and mappings plain."""
    import hydra

    return hydra.utils.instantiate(dict(config), _convert_="all")


def config_of(value: Any) -> Any:
    """The config `build` turns into `value`: a partial of a class as a `_partial_: true` node, a class (a factory
    of its defaults) likewise, a dataclass instance as a `_target_` node of its fields, lists and mappings
    element by element, anything else as it is."""
    if isinstance(value, functools.partial):
        if value.args:
            raise TypeError(f"a component factory takes keyword arguments only, got {value!r}")
        return {"_target_": _path(value.func), "_partial_": True,
                **{key: config_of(item) for key, item in value.keywords.items()}}
    if isinstance(value, type):
        return {"_target_": _path(value), "_partial_": True}
    if dataclasses.is_dataclass(value):
        return {"_target_": _path(type(value)),
                **{field.name: config_of(getattr(value, field.name)) for field in dataclasses.fields(value)}}
    if isinstance(value, (list, tuple)):
        return [config_of(item) for item in value]
    if isinstance(value, Mapping):
        return {key: config_of(item) for key, item in value.items()}
    return value


def _path(target: Callable) -> str:
    return f"{target.__module__}.{target.__qualname__}"
