"""What train.py's and eval.py's tasks share: the package's Hydra configs, plain config nodes, atomic JSON
files, inputs reused across a sweep's jobs, the thread count, the logger and callback groups, the metrics
table."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any, Callable, Mapping

from omegaconf import DictConfig, OmegaConf

from nebp_lightning.atomic import write_atomic
from nebp_lightning.configs import config_dir
from nebp_lightning.hparams import METRIC_KEYS


# the Hydra configs of train.py and eval.py (the repository's conf/, shipped inside an installed package)
CONFIG_DIR = config_dir()


def to_plain(node: Any) -> Any:
    return OmegaConf.to_container(node, resolve=True) if isinstance(node, DictConfig) else node


def write_json(path: Path, content: Mapping) -> Path:
    """Atomic JSON write (atomic.write_atomic): an interrupted run never leaves half a file."""
    return write_atomic(path, json.dumps(content, indent=2, sort_keys=True))


_REUSED: dict[str, Any] = {}  # eval.reuse_inputs: the evaluated split and the estimate, per config they depend on


def reused_inputs(key: Any, make: Callable[[], Any]) -> Any:
    """make() once per process for each key (JSON of the configs it depends on)."""
    text = json.dumps(key, sort_keys=True, default=str)
    if text not in _REUSED:
        _REUSED[text] = make()
    return _REUSED[text]


def format_metrics(metrics: Mapping[str, Any]) -> str:
    keys = METRIC_KEYS
    lines = [f"{'class':<12}" + "".join(f"{k:>9}" for k in keys)]
    rows = [("overall", metrics)] + sorted(metrics.get("per_class", {}).items())
    for name, values in rows:
        lines.append(f"{name:<12}" + "".join(
            f"{values[k]:>9d}" if isinstance(values[k], int) else f"{values[k]:>9.3f}" for k in keys))
    return "\n".join(lines)


def apply_threads(cfg: DictConfig) -> None:
    import torch

    threads = cfg.get("torch_threads")
    if threads:
        torch.set_num_threads(int(threads))


def _instantiate_group(node) -> list:
    import hydra

    if not node:
        return []
    return [hydra.utils.instantiate(item) for item in node.values() if item is not None and "_target_" in item]
