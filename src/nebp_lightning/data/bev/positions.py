"""Where the networks will query a sample's BEV maps: the `positions` a BevStoreWriter keeps the cells around.

The enhancer reads a sample's maps at the sample's detections after the input stage (the measurements'
patches, eq. D2) and, in the next sample's step, at the previous estimate of each PO gated with a measurement
there (eq. D1). A PO detected in this sample has its estimate close to that detection; one this sample's
detections missed but the next sample's found lies near that next detection moved back by its velocity over
the time between. `detection_positions` gives both; the store's margin covers how far an estimate strays.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from nebp_lightning.data.detections import load_detections
from nebp_lightning.data.frames import ClassDetections, Frame
from nebp_lightning.data.input_stage import InputStage
from nebp_lightning.progress import bar

if TYPE_CHECKING:
    from nebp_lightning.data.nuscenes import NuScenesSource


def detection_xy(detections: dict[str, ClassDetections], seconds_back: float = 0.0) -> np.ndarray:
    """[N, 2] float64: every class's detection positions, each moved back by seconds_back times its velocity."""
    xy = [(d.z[:, :2] - seconds_back * d.z[:, 2:4]).numpy() for d in detections.values()]
    return np.concatenate(xy).astype(np.float64) if xy else np.zeros((0, 2))


def frame_positions(frames: list[Frame], next_sample: bool = True) -> dict[str, np.ndarray]:
    """{sample_token: [N, 2]} of one scene's frames (time order): each frame's detections and, with
    next_sample, the next frame's moved back to this frame's time (module docstring)."""
    positions = {}
    for k, frame in enumerate(frames):
        xy = [detection_xy(frame.detections)]
        if next_sample and k + 1 < len(frames):
            later = frames[k + 1]
            xy.append(detection_xy(later.detections, later.timestamp - frame.timestamp))
        positions[frame.sample_token] = np.concatenate(xy)
    return positions


def detection_positions(source: NuScenesSource, next_sample: bool = True, progress: bool = True
                        ) -> dict[str, np.ndarray]:
    """{sample_token: xy [N, 2]} for every sample of source's split, from the frames the tracker sees
    (`source.frames`: the detections inside the ROI, through `source.input_stage`; set the tracker's stage
    first with `source.set_input_stage`, e.g. the one class_params.yaml holds), see `frame_positions`."""
    positions: dict[str, np.ndarray] = {}
    for scene in bar(source.scene_tokens, f"detection positions of split {source.split!r}", unit="scene",
                     enabled=progress):
        positions.update(frame_positions(source.frames(scene), next_sample))
    return positions


def file_positions(path: str | Path, input_stage: InputStage | None = None, progress: bool = True
                   ) -> dict[str, np.ndarray]:
    """{sample_token: xy [N, 2]} of every sample of a detection-results JSON, its boxes through input_stage
    (None: all of them). Without the data set's tables there is no ROI and no scene order, hence no next
    sample's detections: prefer `detection_positions` where the tables are at hand."""
    stage = input_stage if input_stage is not None else InputStage.off()
    return {token: detection_xy(stage.apply(detections))
            for token, detections in load_detections(path, progress=progress).items()}
