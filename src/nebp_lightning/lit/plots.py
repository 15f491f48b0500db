"""A bird's-eye-view figure of declared tracks against the ground truth of one scene."""

from __future__ import annotations

from collections import defaultdict

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def bev_figure(track_points: dict[str, list[tuple[float, float]]], truth_points: dict[str, list[tuple[float, float]]],
               ego_points: list[tuple[float, float]], title: str):
    """Ground-truth trajectories (grey), declared track trajectories (one colour per id), ego path (black)."""
    fig, ax = plt.subplots(figsize=(7, 7), dpi=90)
    for points in truth_points.values():
        xs, ys = zip(*points)
        ax.plot(xs, ys, color="0.65", lw=3.0, alpha=0.7, zorder=1)
    cmap = plt.get_cmap("tab20")
    for k, (track_id, points) in enumerate(sorted(track_points.items())):
        xs, ys = zip(*points)
        ax.plot(xs, ys, "-o", ms=2.0, lw=1.2, color=cmap(k % 20), zorder=2)
    if ego_points:
        xs, ys = zip(*ego_points)
        ax.plot(xs, ys, "k--", lw=1.0, zorder=3, label="ego")
    ax.plot([], [], color="0.65", lw=3.0, label="ground truth")
    ax.plot([], [], "-o", ms=2.0, color=cmap(0), label="declared tracks")
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title)
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    return fig


class SceneTrace:
    """Collects one scene's declared tracks and ground truth, frame by frame, for `bev_figure`."""

    def __init__(self) -> None:
        self.tracks: dict[str, list[tuple[float, float]]] = defaultdict(list)
        self.truth: dict[str, list[tuple[float, float]]] = defaultdict(list)
        self.ego: list[tuple[float, float]] = []

    def add(self, frame, tracks_by_class) -> None:
        self.ego.append(tuple(frame.ego_xy))
        for box in frame.ground_truth:
            self.truth[f"{box.tracking_name}-{box.instance}"].append(tuple(box.xy))
        for name, tracks in tracks_by_class.items():
            declared = tracks.only_declared()
            for track_id, xy in zip(declared.ids.tolist(), declared.state[:, :2].detach().tolist()):
                self.tracks[f"{name}-{track_id}"].append(tuple(xy))

    def figure(self, title: str):
        return bev_figure(dict(self.tracks), dict(self.truth), self.ego, title)
