"""The networks of a checkpoint written before they were components, as components.

Such a checkpoint names the networks' class by `model.architecture` ('nebp_plus' or 'nebp') and records
`model.networks` as one flat mapping of feature switches (`use_affinity`, `use_shape`, ...) and sizes, with the
clutter network's rate as `model.clutter_lr`. `component_config` gives the `_target_` config of today's classes
that builds the same networks: the same parameters, created in the same order under the same names, so that the
checkpoint's weights load and track as before.
"""

from __future__ import annotations

from typing import Any, Mapping

ENCODER = "nebp_lightning.nn.encoder.BevEncoder"
NEBP_PLUS = {"use_affinity": True, "use_false_alarm": True, "use_motion": True, "use_box": True, "use_shape": True,
             "use_heat": True, "use_bp": True, "use_score": False, "use_class": False, "patch_size": 8, "shape_dim": 64,
             "heat_dim": 32, "encoder_conv_channels": [32, 32], "encoder_hidden": [128],
             "similarity_hidden": [64, 32], "weight_hidden": [128, 64], "affinity_hidden": [16, 16],
             "false_alarm_hidden": [128, 64], "motion_scale": 1.0, "box_scale": 1.0, "negative_slope": 0.01,
             "false_alarm_form": "coefficient", "encoder_statistics": False, "heat_class_aligned": False,
             "clutter_intensity": False, "clutter_hidden": [32, 32], "clutter_cross": False, "affinity_pairs": "gated"}
NEBP = {"use_affinity": True, "use_false_alarm": True, "use_motion": True, "use_shape": True, "use_box": False,
        "use_heat": False, "use_bp": True, "use_score": True, "use_class": True, "patch_size": 8, "shape_dim": 64,
        "heat_dim": 32, "encoder_conv_channels": [32, 32], "encoder_hidden": [128], "node_dim": 32, "edge_dim": 32,
        "class_dim": 8, "gnn_hidden": [64], "false_alarm_hidden": [64, 32], "gnn_passes": 3, "gnn_exchanges": 1,
        "bp_iterations": 10, "affinity_pairs": "gated", "false_alarm_threshold": 0.5, "false_alarm_sharpness": None,
        "motion_scale": [10.0, 10.0, 2.0, 2.0], "box_scale": 1.0, "negative_slope": 0.01}


def is_flat(networks: Mapping[str, Any]) -> bool:
    """Whether a checkpoint's `networks` hyper-parameter is the flat mapping of the architecture's switches."""
    return "_target_" not in networks


def component_config(architecture: str, networks: Mapping[str, Any], clutter_lr: float = 1.0e-2) -> dict[str, Any]:
    """The `model.networks` config of today's classes for the flat `networks` of `architecture`."""
    if architecture == "nebp_plus":
        return _nebp_plus({**NEBP_PLUS, **networks}, clutter_lr)
    if architecture == "nebp":
        return _nebp({**NEBP, **networks})
    raise ValueError(f"model.architecture={architecture!r} is not an architecture; known: nebp_plus, nebp")


def _on(flat: Mapping[str, Any], names: tuple[str, ...]) -> list[str]:
    return [name for name in names if flat[f"use_{name}"]]


def _encoder(flat: Mapping[str, Any], **extra: Any) -> dict[str, Any] | None:
    maps = _on(flat, ("shape", "heat"))
    return {"_target_": ENCODER, "_partial_": True, "maps": maps, "patch_size": flat["patch_size"],
            "shape_dim": flat["shape_dim"], "heat_dim": flat["heat_dim"],
            "conv_channels": flat["encoder_conv_channels"],
            "hidden": flat["encoder_hidden"], "negative_slope": flat["negative_slope"], **extra} if maps else None


def _nebp_plus(flat: Mapping[str, Any], clutter_lr: float) -> dict[str, Any]:
    slope = flat["negative_slope"]
    affinity = {"_target_": "nebp_lightning.nn.affinity.AffinityNetwork", "_partial_": True,
                "features": _on(flat, ("motion", "box", "shape", "heat", "bp")),
                "similarity_hidden": flat["similarity_hidden"], "weight_hidden": flat["weight_hidden"],
                "affinity_hidden": flat["affinity_hidden"], "motion_scale": flat["motion_scale"],
                "box_scale": flat["box_scale"], "pairs": flat["affinity_pairs"], "negative_slope": slope}
    false_alarm = {"_target_": "nebp_lightning.nn.false_alarm.FalseAlarmNetwork", "_partial_": True,
                   "inputs": _on(flat, ("box", "shape", "heat", "score", "class")),
                   "hidden": flat["false_alarm_hidden"],
                   "box_scale": flat["box_scale"], "form": flat["false_alarm_form"], "negative_slope": slope}
    clutter = {"_target_": "nebp_lightning.nn.clutter.ClutterNetwork", "_partial_": True,
               "hidden": flat["clutter_hidden"], "cross": flat["clutter_cross"], "lr": clutter_lr,
               "negative_slope": slope}
    return {"_target_": "nebp_lightning.nn.nebp_plus.NebpPlusNetworks", "_partial_": True,
            "encoder": _encoder(flat, statistics=flat["encoder_statistics"],
                                heat_class_aligned=flat["heat_class_aligned"]),
            "affinity": affinity if flat["use_affinity"] else None,
            "false_alarm": false_alarm if flat["use_false_alarm"] else None,
            "clutter": clutter if flat["clutter_intensity"] else None}


def _nebp(flat: Mapping[str, Any]) -> dict[str, Any]:
    appearance = _on(flat, ("box", "shape", "heat"))
    gnn = {"_target_": "nebp_lightning.nn.nebp.Gnn",
           "features": _on(flat, ("motion",)) + appearance + _on(flat, ("bp", "class")),
           "node_dim": flat["node_dim"], "edge_dim": flat["edge_dim"], "hidden": flat["gnn_hidden"],
           "passes": flat["gnn_passes"], "exchanges": flat["gnn_exchanges"], "bp_iterations": flat["bp_iterations"],
           "pairs": flat["affinity_pairs"], "motion_scale": flat["motion_scale"]}
    false_alarm = {"_target_": "nebp_lightning.nn.nebp.NebpFalseAlarm",
                   "inputs": appearance + _on(flat, ("score", "class")), "hidden": flat["false_alarm_hidden"],
                   "threshold": flat["false_alarm_threshold"], "sharpness": flat["false_alarm_sharpness"]}
    return {"_target_": "nebp_lightning.nn.nebp.NebpNetworks", "_partial_": True, "encoder": _encoder(flat),
            "gnn": gnn if flat["use_affinity"] else None,
            "false_alarm": false_alarm if flat["use_false_alarm"] else None,
            "class_dim": flat["class_dim"], "box_scale": flat["box_scale"], "negative_slope": flat["negative_slope"]}
