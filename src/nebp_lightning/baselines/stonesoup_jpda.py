"""PEER, not the paper's method: a Stone Soup tracker (Kalman filter + JPDA) behind the GreedyTracker interface.

Built only from Stone Soup components (`pip install nebp-lightning[bench]`, i.e. stonesoup), one tracker per
class: constant-velocity transition model, linear-Gaussian measurement of (x, y, vx, vy), Kalman predictor
and updater, `PDAHypothesiser` (gated by its `prob_gate`), `JPDAwithEHM` association, a two-point
`MultiMeasurementInitiator` and an `UpdateTimeStepsDeleter`, run by `MultiTargetMixtureTracker`. The
model parameters are the BP tracker's per-class `ClassParams` (same detections, same noise levels), so
the comparison is of the algorithms. Stone Soup is imported lazily: without it, construction raises
ImportError saying how to install it.

Output policy as in `GreedyTracker`: an updated track is submitted with the score of its most probable
detection, a coasting track with that score times `coast_decay ** misses`.
"""

from __future__ import annotations

import datetime
from typing import Mapping

import numpy as np

from nebp_lightning.bp.messages import log_clutter_density
from nebp_lightning.bp.params import ClassParams
from nebp_lightning.data.frames import Frame
from nebp_lightning.eval.submission import TrackBox, yaw_to_quaternion

_EPOCH = datetime.datetime(2000, 1, 1)


def _import_stonesoup():
    try:
        import stonesoup  # noqa: F401
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError("the Stone Soup peer needs the optional 'bench' extra: "
                          "pip install 'nebp-lightning[bench]' (stonesoup)") from err


class _Feed:
    """The detector of a Stone Soup tracker: yields the one frame pushed before each `next(tracker)`."""

    def __init__(self) -> None:
        self.pending = None

    def __iter__(self):
        return self

    def __next__(self):
        item, self.pending = self.pending, None
        if item is None:
            raise StopIteration
        return item


class StoneSoupJpdaTracker:
    """PEER Kalman/JPDA tracker from Stone Soup components (module docstring); `step(frame) -> boxes`.

    params: {class: ClassParams} (measurement noise, p_d, clutter, driving noise, birth velocity prior).
    max_misses: frames without an update before a track is deleted.
    """

    def __init__(self, params: Mapping[str, ClassParams], max_misses: int = 3, coast_decay: float = 0.5) -> None:
        _import_stonesoup()
        self.params = dict(params)
        self.max_misses = max_misses
        self.coast_decay = coast_decay
        self.reset()

    def reset(self) -> None:
        self._trackers: dict[str, tuple] = {}
        self._scene_token: str | None = None

    def _build(self, p: ClassParams):
        from stonesoup.dataassociator.neighbour import GNNWith2DAssignment
        from stonesoup.dataassociator.probability import JPDAwithEHM
        from stonesoup.deleter.time import UpdateTimeStepsDeleter
        from stonesoup.hypothesiser.distance import DistanceHypothesiser
        from stonesoup.hypothesiser.probability import PDAHypothesiser
        from stonesoup.initiator.simple import MultiMeasurementInitiator
        from stonesoup.measures import Mahalanobis
        from stonesoup.models.measurement.linear import LinearGaussian
        from stonesoup.models.transition.linear import CombinedLinearGaussianTransitionModel, ConstantVelocity
        from stonesoup.predictor.kalman import KalmanPredictor
        from stonesoup.tracker.simple import MultiTargetMixtureTracker
        from stonesoup.types.state import GaussianState
        from stonesoup.updater.kalman import KalmanUpdater

        q = p.driving_noise_std**2
        transition = CombinedLinearGaussianTransitionModel([ConstantVelocity(q), ConstantVelocity(q)])
        # Stone Soup's state is [x, vx, y, vy]; our measurement is [x, y, vx, vy].
        measurement = LinearGaussian(ndim_state=4, mapping=(0, 2, 1, 3),
                                     noise_covar=np.diag([p.meas_std_pos**2] * 2 + [p.meas_std_vel**2] * 2))
        predictor, updater = KalmanPredictor(transition), KalmanUpdater(measurement)
        clutter_density = p.clutter_mean * float(np.exp(log_clutter_density(p)))
        hypothesiser = PDAHypothesiser(predictor, updater, clutter_spatial_density=clutter_density,
                                       prob_detect=p.detection_prob, prob_gate=0.9999)
        deleter = UpdateTimeStepsDeleter(self.max_misses + 1)
        prior = GaussianState(np.zeros((4, 1)), np.diag([1.0, p.birth_vel_std**2, 1.0, p.birth_vel_std**2]))
        initiator = MultiMeasurementInitiator(
            prior_state=prior, measurement_model=measurement, deleter=UpdateTimeStepsDeleter(2),
            data_associator=GNNWith2DAssignment(DistanceHypothesiser(predictor, updater, Mahalanobis(),
                                                                     missed_distance=4.0)),
            updater=updater, min_points=2)
        feed = _Feed()
        tracker = MultiTargetMixtureTracker(initiator=initiator, deleter=deleter, detector=feed,
                                            data_associator=JPDAwithEHM(hypothesiser), updater=updater)
        tracker.detector_iter = feed
        return tracker, feed, measurement

    def step(self, frame: Frame) -> list[TrackBox]:
        from stonesoup.types.detection import Detection
        from stonesoup.types.update import Update

        if frame.scene_token != self._scene_token:
            self.reset()
            self._scene_token = frame.scene_token
        time = _EPOCH + datetime.timedelta(seconds=float(frame.timestamp))
        boxes: list[TrackBox] = []
        for name, p in self.params.items():
            if name not in self._trackers:
                self._trackers[name] = self._build(p)
            tracker, feed, measurement = self._trackers[name]
            dets = frame.detections.get(name)
            detections = set()
            if dets is not None and len(dets):
                z = dets.z.detach().cpu().double().numpy()
                for j in range(len(dets)):
                    detections.add(Detection(z[j].reshape(4, 1), timestamp=time, measurement_model=measurement,
                                             metadata={"score": float(dets.score[j]), "size": tuple(dets.size[j].tolist()),
                                                       "height": float(dets.height[j]), "yaw": float(dets.yaw[j])}))
            feed.pending = (time, detections)
            _, tracks = next(tracker)
            for track in tracks:
                state = track.state
                misses = 0
                for past in reversed(track.states):
                    if isinstance(past, Update):
                        break
                    misses += 1
                last = next((s for s in reversed(track.states) if isinstance(s, Update)), None)
                meta = _best_metadata(last)
                if meta is None:
                    continue
                x = state.state_vector.ravel()
                boxes.append(TrackBox(
                    sample_token=frame.sample_token, translation=(float(x[0]), float(x[2]), meta["height"]),
                    size=meta["size"], rotation=yaw_to_quaternion(meta["yaw"]), velocity=(float(x[1]), float(x[3])),
                    tracking_id=f"ss-{name}-{track.id}", tracking_name=name,
                    tracking_score=meta["score"] * self.coast_decay**misses))
        return boxes


def _best_metadata(update) -> dict | None:
    """Metadata of the most probable detection of an update (a JPDA mixture or a single hypothesis)."""
    if update is None:
        return None
    hypothesis = update.hypothesis
    candidates = list(hypothesis) if hasattr(hypothesis, "__iter__") else [hypothesis]
    best = None
    for h in candidates:
        if h and getattr(h, "measurement", None) is not None and "score" in h.measurement.metadata:
            weight = float(getattr(h, "probability", 1.0))
            if best is None or weight > best[0]:
                best = (weight, h.measurement.metadata)
    return None if best is None else best[1]
