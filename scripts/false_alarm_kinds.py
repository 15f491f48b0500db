"""Where the oracle's headroom lies: the false detections of a split by kind, and one detection file per kind
with that kind removed, for `eval.py experiment=bp data.detections=FILE` (docs/results.md, "Where the gap
lies").

    python scripts/false_alarm_kinds.py --dataroot DIR --version VERSION --detections DETECTIONS.json --out OUT

A box of a tracking class is true when the devkit's matching would count it: Hungarian assignment on the centre
distance to the sample's annotations of its class, within 2 m (`data/labels.py gated_assignment` with the
devkit's gate, the labels training uses). Every other box of a tracking class is a false detection of one kind, the first that applies:
- confused: within 2 m of an annotation of another tracking class (the object reported as the wrong class);
- displaced: within 4 m of an annotation of its class to which no box is matched (the object's own detection,
  too far off for the devkit's 2 m);
- duplicate: within 4 m of an annotation of its class to which a box is matched (a second box of a detected
  object);
- persistent: a false detection of its class lies within 2 m in the sample before or after (a phantom);
- clutter: the rest.
Boxes of other classes (barrier, traffic_cone) are left alone. OUT/kinds.json holds the counts and mean scores;
OUT/<stem>_without_<kind>.json (and _without_all) the detection file without that kind.

Cost (measured, one core): the 256-scene test file of `data=synthetic_heldout` (251,109 boxes, 75 MB) 19 s; a raw
file of 500 boxes per sample (`val_raw.json` of that world, 320,000 boxes, 84 MB) 17 s at 1.4 GB peak memory. The
whole file is held in memory, so nuScenes val's raw 788 MB file takes about ten times that.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from nebp_lightning.data.classes import TRACKING_CLASSES
from nebp_lightning.data.labels import DEVKIT_GATE, gated_assignment

KINDS = ("confused", "displaced", "duplicate", "persistent", "clutter")
NEAR_OBJECT = 4.0  # m: a false box this close to an annotation of its class belongs to that object
PERSISTENT = 2.0  # m: a false box of the class this close in a neighbouring sample makes it persistent
GATE = DEVKIT_GATE[1]  # m: the devkit's true-positive distance, every class (data/labels.py)


def _nearest(xy: np.ndarray, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(distance, index) of the nearest of points [P, 2] to each xy [N, 2]; (inf, -1) without points."""
    if not len(points):
        return np.full(len(xy), np.inf), np.full(len(xy), -1)
    distance = np.linalg.norm(xy[:, None] - points[None], axis=2)
    return distance.min(1), distance.argmin(1)


def false_kinds(boxes: list[dict], annotations: list[tuple[str, np.ndarray]]) -> list[str | None]:
    """Per box of one sample: None (true, or not a tracking class) or its kind other than persistent, which
    needs the neighbouring samples (`mark_persistent`). annotations: (tracking name, xy [2]) of the sample."""
    kinds: list[str | None] = [None] * len(boxes)
    names = np.array([b["detection_name"] for b in boxes])
    xy = np.array([b["translation"][:2] for b in boxes], dtype=float).reshape(-1, 2)
    gt_names = np.array([a[0] for a in annotations])
    gt_xy = np.array([a[1] for a in annotations], dtype=float).reshape(-1, 2)
    for name in TRACKING_CLASSES:
        rows, gt_rows = np.flatnonzero(names == name), np.flatnonzero(gt_names == name)
        if not len(rows):
            continue
        match = gated_assignment(xy[rows], gt_xy[gt_rows], np.full(len(gt_rows), GATE))
        matched_gt = set(match[match >= 0].tolist())
        near_same, which = _nearest(xy[rows], gt_xy[gt_rows])
        near_other, _ = _nearest(xy[rows], gt_xy[(gt_names != name) & np.isin(gt_names, TRACKING_CLASSES)])
        for k, row in enumerate(rows):
            if match[k] >= 0:
                continue
            if near_other[k] <= GATE:
                kinds[row] = "confused"
            elif near_same[k] <= NEAR_OBJECT:
                kinds[row] = "duplicate" if int(which[k]) in matched_gt else "displaced"
            else:
                kinds[row] = "clutter"
    return kinds


def mark_persistent(results: dict[str, list[dict]], kinds: dict[str, list[str | None]],
                    neighbours: dict[str, list[str]]) -> None:
    """Turn clutter into persistent where a false box of the class lies within PERSISTENT m in a neighbouring
    sample (neighbours: sample token -> the tokens before and after it)."""
    false_xy: dict[tuple[str, str], np.ndarray] = {}  # (sample, class) -> xy [F, 2] of its false boxes
    for token, boxes in results.items():
        rows: dict[str, list] = {}
        for box, kind in zip(boxes, kinds[token]):
            if kind is not None:
                rows.setdefault(box["detection_name"], []).append(box["translation"][:2])
        false_xy.update({(token, name): np.array(xy, dtype=float) for name, xy in rows.items()})
    for token, sample_kinds in kinds.items():
        clutter = [row for row, kind in enumerate(sample_kinds) if kind == "clutter"]
        for name in {results[token][row]["detection_name"] for row in clutter}:
            rows = [row for row in clutter if results[token][row]["detection_name"] == name]
            xy = np.array([results[token][row]["translation"][:2] for row in rows], dtype=float)
            near = np.zeros(len(rows), dtype=bool)
            for other in neighbours.get(token, []):
                if (other, name) in false_xy:
                    near |= _nearest(xy, false_xy[(other, name)])[0] < PERSISTENT
            for row in np.asarray(rows)[near]:
                sample_kinds[row] = "persistent"


def classify(results: dict[str, list[dict]], annotations: dict[str, list[tuple[str, np.ndarray]]],
             neighbours: dict[str, list[str]]) -> dict[str, list[str | None]]:
    """The kind of every box of every sample (None: true or not a tracking class)."""
    kinds = {token: false_kinds(boxes, annotations.get(token, [])) for token, boxes in results.items()}
    mark_persistent(results, kinds, neighbours)
    return kinds


def without(results: dict[str, list[dict]], kinds: dict[str, list[str | None]], drop: str) -> dict[str, list[dict]]:
    """The results without the boxes of kind `drop` ("all": every false box)."""
    return {token: [b for b, k in zip(boxes, kinds[token]) if k is None or (drop != "all" and k != drop)]
            for token, boxes in results.items()}


def summary(results: dict[str, list[dict]], kinds: dict[str, list[str | None]]) -> dict[str, dict]:
    """Per kind (and true): the number of boxes and their mean detection score."""
    scores: dict[str, list[float]] = {kind: [] for kind in ("true",) + KINDS}
    for token, boxes in results.items():
        for box, kind in zip(boxes, kinds[token]):
            if kind is not None:
                scores[kind].append(box["detection_score"])
            elif box["detection_name"] in TRACKING_CLASSES:
                scores["true"].append(box["detection_score"])
    return {kind: {"boxes": len(s), "mean_score": round(float(np.mean(s)), 4) if s else None}
            for kind, s in scores.items()}


def _tables(dataroot: Path, version: str, tokens) -> tuple[dict, dict]:
    from nuscenes.eval.detection.utils import category_to_detection_name

    from nebp_lightning.data.nuscenes import load_tables

    nusc = load_tables(dataroot, version)
    annotations, neighbours = {}, {}
    for token in tokens:
        sample = nusc.get("sample", token)
        neighbours[token] = [t for t in (sample["prev"], sample["next"]) if t]
        rows = []
        for ann_token in sample["anns"]:
            ann = nusc.get("sample_annotation", ann_token)
            name = category_to_detection_name(ann["category_name"])
            if name in TRACKING_CLASSES:
                rows.append((name, np.array(ann["translation"][:2], dtype=float)))
        annotations[token] = rows
    return annotations, neighbours


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataroot", type=Path, required=True)
    parser.add_argument("--version", required=True)
    parser.add_argument("--detections", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)
    try:
        document = json.loads(args.detections.read_text())
        results = document["results"]
    except (OSError, json.JSONDecodeError, KeyError, TypeError) as error:
        print(f"{args.detections}: not a nuScenes detection file with a 'results' field ({error!r})", file=sys.stderr)
        return 2
    try:
        annotations, neighbours = _tables(args.dataroot, args.version, results)
    except KeyError as error:
        print(f"{args.detections}: sample token {error} is not in {args.dataroot / args.version}", file=sys.stderr)
        return 2
    kinds = classify(results, annotations, neighbours)
    args.out.mkdir(parents=True, exist_ok=True)
    counts = summary(results, kinds)
    (args.out / "kinds.json").write_text(json.dumps(counts, indent=2) + "\n")
    for drop in KINDS + ("all",):
        path = args.out / f"{args.detections.stem}_without_{drop}.json"
        path.write_text(json.dumps({**document, "results": without(results, kinds, drop)}))
    print("| kind | boxes | mean score |\n|---|---|---|")
    for kind, row in counts.items():
        print(f"| {kind} | {row['boxes']} | {row['mean_score']} |")
    print(f"wrote {args.out}/kinds.json and {args.detections.stem}_without_<kind>.json for {', '.join(KINDS)}, all")
    return 0


if __name__ == "__main__":
    sys.exit(main())
