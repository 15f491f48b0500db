"""Settings that were tried and removed (docs/results.md, "Tried and not kept"), for the checkpoints that name them.

A checkpoint written before their removal records them among `NebpPlusModule`'s hyper-parameters. It loads when
each has the value that is today's behaviour; one trained with a removed setting on is refused, naming it, since
today's networks cannot reproduce what it learned.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Mapping

from nebp_lightning.bp.params import without_retired_params
from nebp_lightning.errors import CheckpointError

ANY = object()  # a setting that only a removed switch read: any value loads

# hyper-parameter section (None: the module's own arguments) -> {removed setting: today's value}
RETIRED: dict[str | None, dict[str, Any]] = {
    "networks": {"use_range": False, "range_scale": ANY, "use_speed": False, "speed_scale": ANY,
                 "use_support": False, "use_cross_support": False, "affinity_attenuation": False,
                 "affinity_existence": False, "use_proximity": False, "clutter_claim": False,
                 "birth_false_alarm": False, "false_alarm_shape": True, "false_alarm_max_ratio": None,
                 "affinity_trains_encoder": True},
    "loss": {"state_weight": 0.0, "false_alarm_gated": False},
    "tracker": {"score_likelihood": False},
    None: {"affinity_lr_scale": 1.0, "detach_between_frames": False},
}
_CONFIG_PREFIX = {"networks": "model.networks.", "loss": "model.loss.", "tracker": "tracker.", None: "model."}


def current_sections(hparams: Mapping[str, Any], ckpt_path: str | Path) -> dict[str, Any]:
    """The sections of a checkpoint's hyper-parameters that name removed settings (networks, loss, tracker,
    class_params), without them: keyword arguments of `NebpPlusModule.load_from_checkpoint`. A CheckpointError
    naming the checkpoint and the setting when one was set to anything but today's value."""
    sections = {}
    for section, retired in RETIRED.items():
        values = dict(hparams if section is None else hparams.get(section) or {})
        for name, kept in retired.items():
            if name in values and kept is not ANY and values[name] != kept:
                raise CheckpointError(
                    f"ckpt_path={ckpt_path} was trained with {_CONFIG_PREFIX[section]}{name}={values[name]!r}, a "
                    f"setting that was tried and removed (docs/results.md, \"Tried and not kept\", names the last "
                    f"commit that had it); this version loads it only at {kept!r}")
        if section is not None and section in hparams:
            sections[section] = {key: value for key, value in values.items() if key not in retired}
    if hparams.get("class_params") is not None:
        sections["class_params"] = {name: without_retired_params(params) if isinstance(params, Mapping) else params
                                    for name, params in dict(hparams["class_params"]).items()}
    return sections
