"""Ground-truth labels for training the networks (bp-mot.md, "Labels").

- Detections are matched to annotations by Hungarian assignment on xy distance, only pairs within the
  annotation's gate clip(max(width, length), gate_min, gate_max) m; a matched detection is a true detection.
  The gate is the devkit's by default (`data.label_gate=devkit`): 2 m for every class (`DEVKIT_GATE`), the
  centre distance at which the tracking
  evaluation counts a box as a true positive. The NEBP reference implementation's size-dependent gate
  (`REFERENCE_GATE`, 0.6 to 2.0 m) labels a detection the devkit counts as a hit a false alarm whenever it lies
  more than the object's extent away: 17 % of the true pedestrian detections of the embedded train split, which
  D_Far then learns to reject, the BP parameter estimate (data/estimate.py) counts as clutter and the input
  stage's estimate as removable (docs/results.md compares the two gates). `data.label_gate=reference` labels
  as NEBP does (`experiment=paper`).
- A legacy PO keeps the identity of the annotation it carries while that annotation exists and the PO's
  estimate stays inside its gate; freed annotations go to unlabelled POs by Hungarian assignment.
- Association targets are 1 where PO and measurement carry the same identity; false-alarm targets
  (the paper's f_gt_omega) are 1 for true detections.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment

from nebp_lightning.data.frames import ClassDetections
from nebp_lightning.errors import ConfigError

DEVKIT_GATE = (2.0, 2.0)  # (gate_min, gate_max) m: the devkit's true-positive centre distance, every class
REFERENCE_GATE = (0.6, 2.0)  # the NEBP reference implementation's clip(max(width, length), 0.6, 2.0)
LABEL_GATES = {"devkit": DEVKIT_GATE, "reference": REFERENCE_GATE}  # data.label_gate
_INFEASIBLE = 1e9


CPU = torch.device("cpu")  # the identity bookkeeping (numpy, Hungarian matching) runs on the CPU

def _as_numpy(x, columns: int | None = None) -> np.ndarray:
    a = x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)
    a = a.astype(np.float64)
    if columns is not None:
        a = a.reshape(-1, columns)
    return a


def label_gate(name: str) -> tuple[float, float]:
    """(gate_min, gate_max) of a `data.label_gate` name; a ConfigError naming the known ones otherwise."""
    if name not in LABEL_GATES:
        raise ConfigError(f"data.label_gate must be one of {sorted(LABEL_GATES)}, got {name!r}")
    return LABEL_GATES[name]


def annotation_gate(gt_size, gate: tuple[float, float] = DEVKIT_GATE) -> np.ndarray:
    """Gate radius of each annotation [G] from its size [G, 3] (width, length, height):
    clip(max(width, length), *gate)."""
    size = _as_numpy(gt_size, 3)
    return np.clip(np.maximum(size[:, 0], size[:, 1]), gate[0], gate[1])


def gated_assignment(xy_a: np.ndarray, xy_b: np.ndarray, gate_b: np.ndarray) -> np.ndarray:
    """Hungarian assignment of rows a to columns b on xy distance, pairs farther than gate_b excluded.

    Maximises the number of pairs within the gates, then minimises their total distance.
    Returns the column index per row (-1 = unassigned).
    """
    out = np.full(len(xy_a), -1, dtype=np.int64)
    if len(xy_a) == 0 or len(xy_b) == 0:
        return out
    dist = np.linalg.norm(xy_a[:, None, :] - xy_b[None, :, :], axis=-1)
    inside = dist <= gate_b[None, :]
    if not inside.any():
        return out
    cost = np.where(inside, dist, _INFEASIBLE)
    rows, cols = linear_sum_assignment(cost)
    keep = inside[rows, cols]
    out[rows[keep]] = cols[keep]
    return out


def match_detections(det_xy, gt_xy, gt_size, gate: tuple[float, float] = DEVKIT_GATE) -> torch.Tensor:
    """Annotation index per detection [J] (long, -1 = false alarm): gated Hungarian matching on xy.

    det_xy [J, 2], gt_xy [G, 2], gt_size [G, 3] (width, length, height); tensors or arrays; gate: see
    `annotation_gate`.
    """
    det = _as_numpy(det_xy, 2)
    gt = _as_numpy(gt_xy, 2)
    size = _as_numpy(gt_size, 3)
    if len(gt) != len(size):
        raise ValueError(f"match_detections: gt_xy has {len(gt)} rows but gt_size has {len(size)}")
    return torch.from_numpy(gated_assignment(det, gt, annotation_gate(size, gate)))


class IdentityLabeler:
    """Ground-truth identity of every legacy PO over time, for one class in one scene.

    Call `update` once per frame, after the tracker's update, with the POs that exist at that frame. gate: the
    (gate_min, gate_max) of `annotation_gate`.
    """

    def __init__(self, gate: tuple[float, float] = DEVKIT_GATE) -> None:
        self._instance_of_po: dict[int, int] = {}
        self.gate = tuple(gate)

    def reset(self) -> None:
        self._instance_of_po.clear()

    def update(self, po_ids, po_xy, gt_instances, gt_xy, gt_size) -> torch.Tensor:
        """Instance per PO [I] (long, -1 = none).

        po_ids [I]: track ids of the POs; po_xy [I, 2]: their position estimates; gt_instances [G]: the
        instance indices of the frame's annotations, gt_xy [G, 2], gt_size [G, 3].
        """
        ids = [int(i) for i in _as_numpy(po_ids).reshape(-1)]
        xy = _as_numpy(po_xy, 2)
        instances = [int(g) for g in _as_numpy(gt_instances).reshape(-1)]
        gt = _as_numpy(gt_xy, 2)
        gate = annotation_gate(gt_size, self.gate)
        if not (len(ids) == len(xy)):
            raise ValueError(f"IdentityLabeler.update: {len(ids)} po_ids but {len(xy)} po_xy rows")
        if not (len(instances) == len(gt) == len(gate)):
            raise ValueError(
                f"IdentityLabeler.update: gt_instances ({len(instances)}), gt_xy ({len(gt)}) and "
                f"gt_size ({len(gate)}) differ in length"
            )
        column_of_instance = {g: k for k, g in enumerate(instances)}
        result = np.full(len(ids), -1, dtype=np.int64)
        held: set[int] = set()
        for row, po in enumerate(ids):
            instance = self._instance_of_po.get(po)
            k = column_of_instance.get(instance) if instance is not None else None
            if k is not None and instance not in held and np.linalg.norm(xy[row] - gt[k]) <= gate[k]:
                result[row] = instance
                held.add(instance)

        free_rows = np.flatnonzero(result < 0)
        free_cols = np.array([k for k, g in enumerate(instances) if g not in held], dtype=np.int64)
        if len(free_rows) and len(free_cols):
            assigned = gated_assignment(xy[free_rows], gt[free_cols], gate[free_cols])
            for row, col in zip(free_rows, assigned):
                if col >= 0:
                    result[row] = instances[free_cols[col]]

        self._instance_of_po = {po: int(g) for po, g in zip(ids, result) if g >= 0}
        return torch.from_numpy(result)


class SceneLabels:
    """The ground-truth identities of the legacy POs of every class in one scene (one IdentityLabeler per
    class). `update(frame, tracks_by_class)` after a frame's tracker update; `po_instance(name, ids)` then
    labels the next frame's legacy POs (-1: none). gate: see `IdentityLabeler`."""

    def __init__(self, class_names, gate: tuple[float, float] = DEVKIT_GATE) -> None:
        self._labelers = {name: IdentityLabeler(gate) for name in class_names}
        self._po_instance: dict[str, dict[int, int]] = {name: {} for name in class_names}

    def update(self, frame, tracks_by_class) -> None:
        """frame: the Frame just tracked (its ground_truth); tracks_by_class: class -> Tracks after its update."""
        for name, tracks in tracks_by_class.items():
            boxes = [b for b in frame.ground_truth if b.tracking_name == name]
            instances = torch.tensor([b.instance for b in boxes], dtype=torch.long, device=CPU)
            gt_xy = torch.tensor([b.xy for b in boxes], dtype=torch.float64, device=CPU).reshape(-1, 2)
            gt_size = torch.tensor([b.size for b in boxes], dtype=torch.float64, device=CPU).reshape(-1, 3)
            po_instance = self._labelers[name].update(tracks.ids, tracks.state[:, :2].detach(), instances, gt_xy,
                                                      gt_size)
            self._po_instance[name] = dict(zip(tracks.ids.tolist(), po_instance.tolist()))

    def po_instance(self, class_name: str, po_ids, device: torch.device | str = CPU) -> torch.Tensor:
        """[I] long on `device`: the instance each PO carried after the last update (-1 for a PO without one)."""
        known = self._po_instance[class_name]
        return torch.tensor([known.get(int(i), -1) for i in po_ids], dtype=torch.long, device=device)


def association_targets(po_instance, meas_instance, dtype: torch.dtype | None = None) -> torch.Tensor:
    """[I, J] target: 1 where PO i and measurement j carry the same identity (both >= 0), else 0; on the
    device of meas_instance (a tensor) or the CPU."""
    device = meas_instance.device if isinstance(meas_instance, torch.Tensor) else CPU
    po = torch.as_tensor(po_instance, dtype=torch.long, device=device).reshape(-1)
    meas = torch.as_tensor(meas_instance, dtype=torch.long, device=device).reshape(-1)
    same = (po[:, None] == meas[None, :]) & (po[:, None] >= 0) & (meas[None, :] >= 0)
    return same.to(dtype or torch.get_default_dtype())


def false_alarm_targets(meas_instance, dtype: torch.dtype | None = None) -> torch.Tensor:
    """[J] target f_gt_omega: 1 for a true detection (matched to an annotation), 0 for a false alarm; on the
    device of meas_instance (a tensor) or the CPU."""
    device = meas_instance.device if isinstance(meas_instance, torch.Tensor) else CPU
    meas = torch.as_tensor(meas_instance, dtype=torch.long, device=device).reshape(-1)
    return (meas >= 0).to(dtype or torch.get_default_dtype())


def label_detections(dets: ClassDetections, ground_truth: list, name: str,
                     gate: tuple[float, float] = DEVKIT_GATE) -> ClassDetections:
    """A copy of `dets` (ClassDetections) with is_true and gt_instance from gated Hungarian matching to the class's
    annotations (gate: see `annotation_gate`)."""
    boxes = [b for b in ground_truth if b.tracking_name == name]
    if len(dets) and boxes:
        gt_xy = np.array([b.xy for b in boxes], dtype=np.float64)
        gt_size = np.array([b.size for b in boxes], dtype=np.float64)
        index = match_detections(dets.z[:, :2], gt_xy, gt_size, gate)
        instances = torch.tensor([b.instance for b in boxes], dtype=torch.long, device=index.device)
        gt_instance = torch.where(index >= 0, instances[index.clamp(min=0)], index)
    else:  # nothing to match: every detection is a false alarm
        gt_instance = torch.full((len(dets),), -1, dtype=torch.long, device=dets.z.device)
    return dataclasses.replace(dets, is_true=gt_instance >= 0, gt_instance=gt_instance)
