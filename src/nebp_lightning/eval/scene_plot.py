"""One scene of an evaluated run in bird's-eye view, with the evaluation's decisions marked (scripts/render_scene.py).

Per class, the boxes the evaluation kept at the class's reported threshold (the score threshold of its best
MOTA, where metrics_summary.json takes the class's counts) are matched as the devkit matches them, by the fast
evaluator's own code (eval/fast.py: the devkit's filters, track-mean scores and interpolation; centres within
2 m; an object keeps the hypothesis it was last matched to, the rest by assignment; a match to another
hypothesis than the last one is an identity switch). Drawn: the ground-truth boxes (their trajectories grey),
the tracks coloured by identity, false positives, misses and identity switches, the ego path. The marks are the
scene's share of the evaluation's counts: on a split of one scene they are metrics_summary.json's.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from nebp_lightning.errors import ConfigError, MissingFileError


@dataclass
class ClassMarks:
    """The evaluation's decisions for one class in one scene, at the class's threshold."""

    threshold: float
    matches: list[tuple[float, float]] = field(default_factory=list)  # ground-truth positions of MATCHes
    switches: list[tuple[float, float]] = field(default_factory=list)  # of identity switches
    misses: list[tuple[float, float]] = field(default_factory=list)
    false_positives: list[tuple[float, float]] = field(default_factory=list)
    tracks: dict[int, list[tuple[float, float]]] = field(default_factory=dict)  # kept boxes per track, in order
    truth: dict[int, list[tuple[float, float]]] = field(default_factory=dict)  # ground truth per object

    def counts(self) -> dict[str, int]:
        return {"tp": len(self.matches), "fp": len(self.false_positives), "fn": len(self.misses),
                "ids": len(self.switches)}


def class_marks(scene, class_name: str, threshold: float, match_distance: float) -> ClassMarks:
    """The matching of one class of a scene (an `eval.fast.loading.Scene`) at one threshold, frame by frame as
    `eval.fast.matching.SceneRuns` does it, with every box's outcome kept."""
    from nebp_lightning.eval.fast.matching import class_frames, frame_events

    marks = ClassMarks(threshold)
    last: dict[int, int] = {}
    for fr in class_frames(scene, class_name, match_distance):
        keep = fr.score >= threshold
        kept = int(np.count_nonzero(keep))
        hyp, hyp_xy = fr.hyp[keep].tolist(), fr.pred_xy[keep].tolist()
        gt_xy = fr.gt_xy.tolist()
        pairs = frame_events(fr, fr.view(threshold, kept), last, scores=False).pairs if fr.gt and kept else []
        matched_gt, matched_hyp = {i for i, _, _ in pairs}, {j for _, j, _ in pairs}
        for i, _, switch in pairs:
            (marks.switches if switch else marks.matches).append(tuple(gt_xy[i]))
        marks.misses += [tuple(xy) for i, xy in enumerate(gt_xy) if i not in matched_gt]
        marks.false_positives += [tuple(xy) for j, xy in enumerate(hyp_xy) if j not in matched_hyp]
        for code, xy in zip(hyp, hyp_xy):
            marks.tracks.setdefault(code, []).append(tuple(xy))
        for code, xy in zip(fr.gt, gt_xy):
            marks.truth.setdefault(code, []).append(tuple(xy))
    return marks


def class_thresholds(details: dict[str, Any]) -> dict[str, float]:
    """Per class of metrics_details.json, the threshold of its best MOTA (the first one), where the devkit takes
    the class's reported counts; classes without one (no ground truth, no recall reached) are left out."""
    out = {}
    for name, md in details.items():
        mota = np.array(md["mota"], dtype=float)
        if not np.all(np.isnan(mota)):
            out[name] = float(md["confidence"][int(np.nanargmax(mota))])
    return out


@dataclass
class SceneView:
    """What render_scene draws: the scene's name, its marks per class, the ego path and the ground-truth boxes."""

    name: str
    token: str
    marks: dict[str, ClassMarks]
    ego: list[tuple[float, float]]
    boxes: list[tuple[float, float, float, float, float]]  # ground truth kept by the filters: x, y, w, l, yaw

    def counts(self) -> dict[str, dict[str, int]]:
        return {name: marks.counts() for name, marks in sorted(self.marks.items())}


def _run_data(run: Path):
    import yaml

    from nebp_lightning.data.resolve import resolve_data

    config_path = run / ".hydra" / "config.yaml"
    if not config_path.is_file():
        raise MissingFileError(f"--run {run}: {config_path} does not exist (not a run directory of eval.py or "
                               f"train.py)")
    for name in ("tracking_results.json", "metrics_details.json"):
        if not (run / name).is_file():
            raise MissingFileError(f"--run {run}: {run / name} does not exist (an evaluated run writes it)")
    return resolve_data(yaml.safe_load(config_path.read_text())["data"])


def scene_view(run: str | os.PathLike, scene: str) -> SceneView:
    """The marks of scene `scene` (a scene token or name of the run's split) of run directory `run`."""
    from nebp_lightning.data.nuscenes import load_tables
    from nebp_lightning.data.detections import yaw_of_quaternion
    from nebp_lightning.eval.fast.loading import load_scenes, split_sample_tokens
    from nebp_lightning.eval.protocol import devkit_config

    run = Path(run)
    paths = _run_data(run)
    nusc = load_tables(paths.dataroot, paths.version)
    tokens, _ = split_sample_tokens(nusc, paths.dataroot, paths.version, paths.split)
    order = list(dict.fromkeys(nusc.get("sample", t)["scene_token"] for t in tokens))
    records = [nusc.get("scene", token) for token in order]
    chosen = [k for k, record in enumerate(records) if scene in (record["token"], record["name"])]
    if not chosen:
        names = ", ".join(record["name"] for record in records[:8])
        raise ConfigError(f"--scene {scene}: no scene of split {paths.split!r} of {paths.dataroot / paths.version} "
                          f"has that token or name (its scenes: {names}{', ...' if len(records) > 8 else ''})")
    index = chosen[0]
    cfg = devkit_config()
    scenes, _ = load_scenes(nusc, paths.dataroot, paths.version, paths.split, run / "tracking_results.json", cfg)
    thresholds = class_thresholds(json.loads((run / "metrics_details.json").read_text()))
    marks = {name: class_marks(scenes[index], name, threshold, float(cfg.dist_th_tp))
             for name, threshold in thresholds.items()}
    kept = {(b[0], b[2], b[3]) for boxes in scenes[index].gt for b in boxes}  # after the devkit's filters
    ego, boxes = [], []
    token = records[index]["first_sample_token"]
    while token:
        sample = nusc.get("sample", token)
        pose = nusc.get("ego_pose", nusc.get("sample_data", sample["data"]["LIDAR_TOP"])["ego_pose_token"])
        ego.append(tuple(pose["translation"][:2]))
        for ann in (nusc.get("sample_annotation", a) for a in sample["anns"]):
            x, y = ann["translation"][:2]
            if (ann["instance_token"], x, y) in kept:
                yaw = float(yaw_of_quaternion(np.array(ann["rotation"], dtype=float)))
                boxes.append((x, y, ann["size"][0], ann["size"][1], yaw))
        token = sample["next"]
    return SceneView(records[index]["name"], records[index]["token"], marks, ego, boxes)


def _footprint(x: float, y: float, width: float, length: float, yaw: float) -> np.ndarray:
    corners = np.array([[length, width], [length, -width], [-length, -width], [-length, width]]) / 2.0
    rotation = np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]])
    return corners @ rotation.T + np.array([x, y])


def figure(view: SceneView, title: str = ""):
    """The bird's-eye view of a SceneView (a matplotlib figure)."""
    os.environ.setdefault("MPLBACKEND", "Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Polygon

    fig, ax = plt.subplots(figsize=(9, 9), dpi=100)
    for box in view.boxes:
        ax.add_patch(Polygon(_footprint(*box), closed=True, fill=False, edgecolor="0.6", lw=0.6, zorder=1))
    cmap = plt.get_cmap("tab20")
    for k, (name, marks) in enumerate(sorted(view.marks.items())):
        for points in marks.truth.values():
            xs, ys = zip(*points)
            ax.plot(xs, ys, color="0.75", lw=2.5, alpha=0.6, zorder=1)
        for code, points in sorted(marks.tracks.items()):
            xs, ys = zip(*points)
            ax.plot(xs, ys, "-o", ms=2.5, lw=1.2, color=cmap((7 * k + code) % 20), zorder=2)
    counts = {key: sum(c[key] for c in view.counts().values()) for key in ("tp", "fp", "fn", "ids")}
    for key, attr, style, label in (("fp", "false_positives", dict(marker="x", color="red", s=40), "false positives"),
                                    ("fn", "misses", dict(marker="o", facecolors="none", edgecolors="darkorange",
                                                          s=60, linewidths=1.5), "misses"),
                                    ("ids", "switches", dict(marker="*", color="magenta", s=160), "identity switches")):
        points = [xy for marks in view.marks.values() for xy in getattr(marks, attr)]
        xs, ys = zip(*points) if points else ((), ())
        ax.scatter(xs, ys, zorder=4, label=f"{label} ({counts[key]})", **style)
    if view.ego:
        xs, ys = zip(*view.ego)
        ax.plot(xs, ys, "k--", lw=1.0, zorder=3, label="ego")
    ax.plot([], [], color="0.75", lw=2.5, label=f"ground truth ({counts['tp'] + counts['ids'] + counts['fn']} boxes)")
    ax.plot([], [], "-o", ms=2.5, color=cmap(0), label="tracks, one colour per identity")
    ax.set_aspect("equal", adjustable="datalim")  # metres alike on both axes, the figure filled
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title or f"scene {view.name}")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    return fig
