"""A trained `NebpPlusModule` from a checkpoint written by train.py: its content checked, settings removed since
and networks written before they were components translated, its BEV widths checked against the data's."""

from __future__ import annotations

import zipfile
from pathlib import Path
from typing import Any

import torch

from nebp_lightning.data.bev import NoBev
from nebp_lightning.errors import CheckpointError, ConfigError, MissingFileError
from nebp_lightning.lit.enhancer import check_patch_size, make_bev_source
from nebp_lightning.lit.flat_networks import component_config, is_flat
from nebp_lightning.lit.module import NebpPlusModule
from nebp_lightning.lit.retired import current_sections


def read_checkpoint(ckpt_path: str | Path) -> dict[str, Any]:
    """The content of a checkpoint written by train.py; a CheckpointError naming the path and why otherwise."""
    path = Path(ckpt_path)
    if path.is_dir():
        raise MissingFileError(f"ckpt_path={path} is a directory, not a checkpoint file (train.py resumes from "
                               f"one, e.g. {path / 'checkpoints' / 'last.ckpt'})")
    if not path.is_file():
        raise MissingFileError(f"ckpt_path={path} does not exist")
    if not zipfile.is_zipfile(path):
        raise CheckpointError(f"ckpt_path={path} is not a checkpoint: not an archive written by torch.save "
                              f"({path.stat().st_size} bytes)")
    try:
        # on the host: its settings and optimizer state are read here, not computed with (a checkpoint
        # written on a GPU reads on a CPU-only machine); load_module puts the weights on their device
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:
        reason = (str(err).strip().splitlines() or [""])[0]
        raise CheckpointError(f"ckpt_path={path} cannot be read as a checkpoint ({type(err).__name__}: {reason})") \
            from err
    missing = [key for key in ("state_dict", "hyper_parameters", "epoch")
               if not isinstance(checkpoint, dict) or key not in checkpoint]
    if missing:
        raise CheckpointError(f"ckpt_path={path} is not a checkpoint written by train.py (no {', '.join(missing)})")
    return checkpoint


def load_module(ckpt_path: str | Path, bev: str | None, dataroot,
                device: torch.device | str = "cpu") -> NebpPlusModule:
    """A trained module from a checkpoint, on `device` (its weights and its tracker), in eval mode, with the
    BEV source of the data. A checkpoint that names settings removed since (`lit.retired`) loads without them,
    one written with flat networks settings (`lit.flat_networks`) with them as components."""
    hparams = read_checkpoint(ckpt_path)["hyper_parameters"]
    sections = current_sections(hparams, ckpt_path)
    if is_flat(sections.get("networks") or {}):  # written before the networks were components
        sections["networks"] = component_config(hparams.get("architecture", "nebp_plus"),
                                                sections.get("networks") or {}, hparams.get("clutter_lr", 1.0e-2))
    try:
        module = NebpPlusModule.load_from_checkpoint(Path(ckpt_path), map_location=torch.device(device), **sections)
    except (TypeError, KeyError, RuntimeError) as err:  # hyper-parameters or weights of another model version
        raise CheckpointError(f"ckpt_path={ckpt_path} does not fit this NebpPlusModule "
                              f"({type(err).__name__}: {(str(err).strip().splitlines() or [''])[0]})") from err
    module.to(torch.device(device)).eval()  # a module without weights too: its tracker follows (`_apply`)
    module.bev = make_bev_source(bev, dataroot) if module.hparams.bev_available else NoBev()
    check_bev_widths(module, bev, ckpt_path)
    check_patch_size(module.networks, module.bev, bev)
    return module


def check_bev_widths(module: NebpPlusModule, bev: str | None, ckpt_path: str | Path) -> None:
    """A ConfigError, before any tracking, if the networks of a checkpoint read BEV maps of other widths (or of
    another known heat layout) than the data's `module.bev`. A data set without maps is left to the caller
    (`cli.checkpoint_tracker` says what to give instead)."""
    encoder, source = module.networks.encoder, module.bev
    if encoder is None or not source.has_features:
        return
    hparams = module.hparams
    trained = (int(hparams.get("shape_channels", 64)), int(hparams.get("heat_channels", 32)))
    given = (source.shape_channels, source.heat_channels)
    if (encoder.shape is not None and trained[0] != given[0]) or (encoder.heat is not None and trained[1] != given[1]):
        raise ConfigError(f"ckpt_path={ckpt_path} was trained on BEV maps of {trained[0]} shape and {trained[1]} heat "
                          f"channels; data.bev={bev} has {given[0]} shape and {given[1]} heat channels: give maps of "
                          f"the checkpoint's widths, or train on these")
    layout = encoder.heat_layout
    if encoder.heat is not None and layout is not None and source.heat_layout is not None \
            and tuple(layout) != tuple(source.heat_layout):
        raise ConfigError(f"ckpt_path={ckpt_path} was trained on BEV heat maps of layout {list(layout)}; data.bev={bev} "
                          f"has heat layout {list(source.heat_layout)}")
