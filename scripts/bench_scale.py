"""Cost of every stage of `eval.py experiment=bp` against the number of scenes, on raw detector files.

    python scripts/bench_scale.py                                 # 10, 50 and 150 validation scenes, raw input
    python scripts/bench_scale.py --scenes 10 50 150 --clean --evaluator none --out outputs/bench_scale
    python scripts/bench_scale.py --scenes 150 --scene-batch 1 8 16      # scenes stepping together (eval.scene_batch)

For each size the embedded world is generated with that many validation scenes (500 boxes per sample with
the raw files, as a real detector writes them; cached like every synthetic data set) and, in a fresh
process, the pipeline runs stage by stage with its wall time and the process's peak resident memory after
it: nuScenes table load, detection parse, estimation (input stage, then BP parameters, on the train split),
frame building (ROI, input stage, labels), tracking (Gaussian backend), and the evaluation of the written
submission (`--evaluator devkit`, `fast`: the devkit-exact fast evaluator, `none` to skip it). Writes `scale.json` and
`scale.md` into --out.
"""

from __future__ import annotations

import argparse
import itertools
import json
import multiprocessing
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import yaml

def _peak_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run_size(num_scenes: int, raw: bool, evaluator: str, out_dir: str, scene_batch: int = 1) -> dict:
    """One size in this (child) process; returns seconds and peak MB after each stage."""
    import torch

    from nebp_lightning.cli import CONFIG_DIR, estimated_params, tracker_config
    from nebp_lightning.data.nuscenes import NuScenesSource, load_tables
    from nebp_lightning.data.resolve import resolve_data
    from nebp_lightning.eval.submission import TrackingSubmission
    from nebp_lightning.tracking import build_class_params, make_tracker, track_scenes

    torch.set_num_threads(1)
    out = Path(out_dir) / f"scenes-{num_scenes}-{'raw' if raw else 'clean'}"
    out.mkdir(parents=True, exist_ok=True)
    stages: dict[str, dict[str, float]] = {}

    def timed(name, fn):
        start = time.perf_counter()
        value = fn()
        stages[name] = {"seconds": time.perf_counter() - start, "peak_mb": _peak_mb()}
        return value

    paths = timed("generate (cached)", lambda: resolve_data({"kind": "synthetic", "raw_detections": raw,
                                                              "synthetic": {"num_val_scenes": num_scenes}}))
    timed("table load", lambda: load_tables(paths.dataroot, paths.version))
    stage_cfg = yaml.safe_load((CONFIG_DIR / "input_stage" / "default.yaml").read_text())
    tracker_cfg = tracker_config("gaussian", paths.roi_half_width)
    estimated, stage = timed("estimation (train split: parse, stage, BP)",
                             lambda: estimated_params(paths, tracker_cfg, out, stage_cfg))
    source = timed("detection parse", lambda: NuScenesSource(paths.dataroot, paths.version, paths.split,
                                                             paths.detections, paths.roi_half_width, stage,
                                                             progress=False))
    scenes = timed("frame building", lambda: [(t, source.frames(t)) for t in source.scene_tokens])
    tracker = make_tracker(tracker_cfg, build_class_params(tracker_cfg["params"], None, estimated), 0)
    submission = TrackingSubmission(source.sample_tokens())
    stats = timed("tracking", lambda: track_scenes(scenes, tracker, submission, progress=False,
                                                   scene_batch=scene_batch))
    result = timed("write submission", lambda: submission.write(out / "tracking_results.json"))
    metrics = {}
    if evaluator != "none":
        from nebp_lightning.eval.devkit import evaluate_tracking

        metrics = timed(f"evaluation ({evaluator})", lambda: evaluate_tracking(
            result, paths.dataroot, paths.version, paths.split, out, fast=evaluator == "fast", nusc=source.nusc))
    frames = sum(len(f) for _, f in scenes)
    boxes = sum(len(d) for _, fs in scenes for f in fs for d in f.detections.values())
    return {"scenes": num_scenes, "raw": raw, "scene_batch": scene_batch, "frames": frames,
            "boxes_after_stage_per_frame": boxes / max(frames, 1),
            "detections_mb": paths.detections.stat().st_size / 1e6, "stages": stages,
            "tracking_frames_per_second": stats.as_dict()["frames_per_second"],
            "amota": metrics.get("amota"), "amotp": metrics.get("amotp")}


def markdown(rows: list[dict]) -> str:
    names = list(dict.fromkeys(n for r in rows for n in r["stages"]))
    head = ("| scenes | input | scenes per step | file MB | " + " | ".join(f"{n} s" for n in names)
            + " | peak MB | frames/s | AMOTA |")
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        cells = [f"{r['stages'][n]['seconds']:.1f}" if n in r["stages"] else "" for n in names]
        peak = max(s["peak_mb"] for s in r["stages"].values())
        amota = f"{r['amota']:.3f}" if r["amota"] is not None else "-"
        lines.append(f"| {r['scenes']} | {'raw' if r['raw'] else 'clean'} | {r.get('scene_batch', 1)} | "
                     f"{r['detections_mb']:.0f} | "
                     + " | ".join(cells) + f" | {peak:.0f} | {r['tracking_frames_per_second']:.0f} | {amota} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scenes", type=int, nargs="+", default=[10, 50, 150])
    parser.add_argument("--clean", action="store_true", help="the clean detection files instead of the raw ones")
    parser.add_argument("--evaluator", choices=["devkit", "fast", "none"], default="none")
    parser.add_argument("--scene-batch", type=int, nargs="+", default=[1],
                        help="scenes stepping together in the tracking stage (eval.scene_batch); a row per value")
    parser.add_argument("--out", default="outputs/bench_scale")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    context = multiprocessing.get_context("spawn")
    for num_scenes, scene_batch in itertools.product(args.scenes, args.scene_batch):
        with ProcessPoolExecutor(1, mp_context=context) as pool:  # a fresh process: its own peak memory
            row = pool.submit(run_size, num_scenes, not args.clean, args.evaluator, str(out), scene_batch).result()
        rows.append(row)
        print(json.dumps(row), flush=True)
    (out / "scale.json").write_text(json.dumps({"load": os.getloadavg(), "rows": rows}, indent=2))
    text = markdown(rows)
    (out / "scale.md").write_text(text)
    print(text)
    return rows


if __name__ == "__main__":
    main(sys.argv[1:])
