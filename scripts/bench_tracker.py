"""Benchmark the BP tracker (particle and Gaussian belief backends) against peers on the same detections.

    python scripts/bench_tracker.py                       # embedded default data set, validation scenes
    python scripts/bench_tracker.py --raw                 # the same detections as a raw detector file
    python scripts/bench_tracker.py --particles 100 1000 10000 --backends particle gaussian \\
        --peers greedy stonesoup --scaling 10 50 100 200 500 --out outputs/bench
    python scripts/bench_tracker.py --dataroot DIR --version VERSION --split SPLIT --detections DET.json \\
        [--train-split SPLIT --train-detections DET.json]
    python scripts/bench_tracker.py --raw --backends gaussian --scene-batch 1 4   # also 4 scenes per step

Per configuration (each in a fresh process, so that peak memory is its own): frames per second of the
tracking loop alone (all classes of a frame are one frame; loading, box building and evaluation excluded;
the fastest of --repeats timed repetitions: this virtual machine's speed varies by up to 40 % between
runs), milliseconds per frame (median, 95th percentile), peak resident memory, and AMOTA / AMOTP / IDS from
the official devkit evaluation. Peers, run in the same invocation on the same frames: `greedy` (our
CenterPoint-style BASELINE, `nebp_lightning.baselines.greedy`) and `stonesoup` (Kalman filter + JPDA from
Stone Soup, the optional `bench` extra; skipped with a note when it is not installed). The scaling run
tracks 10..500 objects per frame at constant density (synthetic, one class) and reports ms per frame.
With --scene-batch B, our trackers also track B scenes per step (`eval.scene_batch`, `bp.scene_batch`): frames/s
is then the throughput, and ms per frame a frame's share of its batched step. Every tracker sees the
detections after the input stage estimated from the train split (as `eval.py` does;
`--no-input-stage`: every box of the file). Writes `bench.json` and `bench.md` into --out and prints the
Markdown table.
"""

from __future__ import annotations

import argparse
import itertools
import multiprocessing
import os
import platform
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict
from pathlib import Path

import numpy as np
import torch
import yaml

from nebp_lightning.bp.params import ClassParams
from nebp_lightning.cli import CONFIG_DIR, estimated_params, tracker_config, write_json
from nebp_lightning.data.frames import ClassDetections
from nebp_lightning.data.nuscenes import NuScenesSource
from nebp_lightning.data.resolve import DataPaths, resolve_data
from nebp_lightning.eval.devkit import evaluate_tracking
from nebp_lightning.eval.submission import TrackingSubmission
from nebp_lightning.tracking import (TrackingStats, build_class_params, current_peak_rss_mb, reset_peak_rss,
                                     track_scenes)

def tracker_defaults(roi_half_width: float) -> dict:
    """The `params` of conf/tracker/particle.yaml (its base included), the ROI filled in."""
    return tracker_config("particle", roi_half_width)["params"]


def input_stage_defaults() -> dict:
    """conf/input_stage/default.yaml: the input stage every command applies, estimated from the train split."""
    return yaml.safe_load((CONFIG_DIR / "input_stage" / "default.yaml").read_text())


def frame_summary(stats: TrackingStats) -> dict:
    ms = np.asarray(stats.frame_seconds) * 1e3
    out = stats.as_dict()
    out["ms_median"] = float(np.median(ms)) if len(ms) else 0.0
    out["ms_p95"] = float(np.percentile(ms, 95)) if len(ms) else 0.0
    return out


def run_configuration(config: dict, scenes: list, params: dict, out_dir: str) -> dict:
    """Track all scenes with one configuration (run in a child process) `config["repeats"]` times, each time
    with a fresh tracker of the same seed; frames/s and ms per frame are those of the fastest repetition
    (the least disturbed by the rest of the machine), the submission is the first one's."""
    torch.set_num_threads(config["threads"])
    sample_tokens = [f.sample_token for _, frames in scenes for f in frames]
    submissions, all_stats = [], []
    for _ in range(max(1, config.get("repeats", 1))):
        submission = TrackingSubmission(sample_tokens)
        all_stats.append(track_once(config, scenes, params, submission))
        submissions.append(submission)
    stats = min(all_stats, key=lambda st: st.tracking_seconds)
    result = frame_summary(stats)
    result["frames_per_second_runs"] = [st.as_dict()["frames_per_second"] for st in all_stats]
    result["submission"] = str(submissions[0].write(Path(out_dir) / f"{config['name']}" / "tracking_results.json"))
    return result


def track_once(config: dict, scenes: list, params: dict, submission: TrackingSubmission) -> TrackingStats:
    kind = config["tracker"]
    if kind == "ours":
        from nebp_lightning.tracking import make_tracker

        per_class = {name: p.replace(num_particles=config["particles"]) for name, p in params.items()}
        tracker = make_tracker({"backend": config["backend"], "motion_model": "constant_acceleration"}, per_class,
                               seed=config.get("seed", 0))
        return track_scenes(scenes, tracker, submission, progress=False, scene_batch=config.get("scene_batch", 1))
    if kind == "greedy":
        from nebp_lightning.baselines.greedy import GreedyTracker

        tracker = GreedyTracker()
    else:
        from nebp_lightning.baselines.stonesoup_jpda import StoneSoupJpdaTracker

        tracker = StoneSoupJpdaTracker(params)
    stats = TrackingStats()
    reset_peak_rss()  # the loop's own peak memory, as track_scenes measures it
    for _, frames in scenes:
        tracker.reset()
        for frame in frames:
            start = time.perf_counter()
            boxes = tracker.step(frame)
            elapsed = time.perf_counter() - start
            stats.frames += 1
            stats.tracking_seconds += elapsed
            stats.frame_seconds.append(elapsed)
            submission.add(boxes)
    stats.peak_rss_mb = current_peak_rss_mb()
    return stats


def in_child(fn, *args):
    """fn(*args) in a fresh spawned process: its peak RSS is that configuration's own."""
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        return pool.submit(fn, *args).result()


# --- scaling run -------------------------------------------------------------------------------------------
DENSITY = 50.0 / 100.0**2  # objects per m^2 (50 objects on 100 m x 100 m)
CLUTTER_DENSITY = 3.0 / 108.0**2  # false alarms per m^2 and frame


def scaling_run(num_objects: int, backend: str, particles: int, threads: int, frames: int = 16, seed: int = 0) -> dict:
    """ms per frame for num_objects constant-velocity objects (p_d 0.9, Poisson clutter) at constant density."""
    torch.set_num_threads(threads)
    half = 0.5 * (num_objects / DENSITY) ** 0.5
    rng = np.random.default_rng(seed)
    params = ClassParams(num_particles=particles, roi_half_width=half, clutter_mean=CLUTTER_DENSITY * (2 * half) ** 2,
                         detection_prob=0.9, birth_mean=0.5, meas_std_pos=0.3, meas_std_vel=0.5,
                         driving_noise_std=1.0, clutter_vel_max=10.0)
    if backend == "gaussian":
        from nebp_lightning.bp.gaussian import GaussianClassTracker as Tracker
    else:
        from nebp_lightning.bp.tracker import ClassTracker as Tracker
    tracker = Tracker(params, seed=seed)
    xy = rng.uniform(-half, half, (num_objects, 2))
    v = rng.normal(0, 2.0, (num_objects, 2))
    times, pos_counts = [], []
    for k in range(frames):
        truth = np.concatenate([xy + v * 0.5 * k, v], 1)
        z = truth[rng.random(num_objects) < 0.9] + rng.normal(0, [0.3, 0.3, 0.5, 0.5], (1, 4))
        clutter = np.concatenate([rng.uniform(-half, half, (rng.poisson(params.clutter_mean), 2)),
                                  rng.uniform(-10, 10, (0, 2)).reshape(-1, 2)], 0)
        clutter = np.concatenate([clutter, rng.uniform(-10, 10, (len(clutter), 2))], 1)
        z = torch.as_tensor(np.concatenate([z, clutter]), dtype=torch.float64)
        start = time.perf_counter()
        with torch.inference_mode():
            tracker.step(ClassDetections.from_z(z), 0.5 * k)
        times.append(time.perf_counter() - start)
        pos_counts.append(len(tracker.pos))
    steady = times[frames // 2:]
    return {"objects": num_objects, "backend": backend, "particles": particles if backend == "particle" else None,
            "ms_median": 1e3 * statistics.median(steady), "pos_per_frame": float(np.mean(pos_counts[frames // 2:])),
            "peak_rss_mb": current_peak_rss_mb()}


def seed_summaries(rows: list[dict]) -> list[dict]:
    """One row per configuration: the runs of a particle configuration over several seeds are averaged
    (AMOTA, AMOTP, IDS, frames/s, ms; peak memory is the largest) and keep their AMOTA range."""
    out, groups = [], {}
    for row in rows:
        groups.setdefault(row.get("group", row["name"]), []).append(row)
    for name, group in groups.items():
        if len(group) == 1:
            out.append(group[0])
            continue
        mean = lambda key: float(np.mean([r[key] for r in group]))  # noqa: E731
        summary = {**group[0], "name": name, "seeds": [r["seed"] for r in group],
                   "amota_runs": [r["amota"] for r in group], "peak_rss_mb": max(r["peak_rss_mb"] for r in group)}
        for key in ("amota", "amotp", "mota", "ids", "recall", "frames_per_second", "ms_median", "ms_p95"):
            summary[key] = mean(key)
        out.append(summary)
    return out


# --- table -------------------------------------------------------------------------------------------------
COLUMNS = ("tracker", "AMOTA", "AMOTP", "IDS", "frames/s", "ms median", "ms p95", "peak MB", "AMOTA / ours",
           "frames/s / ours")


def table_rows(rows: list[dict], reference: dict | None) -> list[list[str]]:
    out = []
    for r in rows:
        ratio = lambda key: (f"{r[key] / reference[key]:.2f}" if reference and reference[key] else "")  # noqa: E731
        amota = f"{r['amota']:.3f}"
        if r.get("amota_runs"):
            amota += f" ({min(r['amota_runs']):.3f}-{max(r['amota_runs']):.3f}, {len(r['amota_runs'])} seeds)"
        ids = f"{r['ids']:.1f}" if isinstance(r["ids"], float) else str(r["ids"])
        out.append([r["label"], amota, f"{r['amotp']:.3f}", ids, f"{r['frames_per_second']:.1f}",
                    f"{r['ms_median']:.2f}", f"{r['ms_p95']:.2f}", f"{r['peak_rss_mb']:.0f}", ratio("amota"),
                    ratio("frames_per_second")])
    return out


def markdown(rows: list[dict], reference: dict | None, scaling: list[dict], machine: dict) -> str:
    lines = [f"Machine: {machine['cpus']} CPUs, torch {machine['torch']} with {machine['threads']} thread(s), "
             f"load average before the run {machine['load_before']}, after {machine['load_after']}; frames/s and ms "
             f"are the fastest of {machine['repeats']} timed repetition(s).", "",
             "| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    lines += ["| " + " | ".join(cells) + " |" for cells in table_rows(rows, reference)]
    if reference:
        lines += ["", f"Ratios are to `{reference['label']}`."]
    if scaling:
        lines += ["", "Scaling (one class, constant density, steady-state ms per frame):", "",
                  "| objects | backend | particles | POs | ms per frame |", "|---|---|---|---|---|"]
        lines += [f"| {s['objects']} | {s['backend']} | {s['particles'] or ''} | {s['pos_per_frame']:.0f} | "
                  f"{s['ms_median']:.2f} |" for s in scaling]
    return "\n".join(lines) + "\n"


def load_data(args) -> DataPaths:
    if args.dataroot is None:
        return resolve_data({"kind": "synthetic", "train_split": "synth_train", "raw_detections": args.raw})
    return resolve_data({"kind": "nuscenes", "dataroot": args.dataroot, "version": args.version, "split": args.split,
                         "detections": args.detections, "train_split": args.train_split,
                         "train_detections": args.train_detections, "roi_half_width": args.roi_half_width})


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dataroot", default=None, help="nuScenes-format root (default: the embedded data set)")
    parser.add_argument("--version", default=None)
    parser.add_argument("--split", default=None)
    parser.add_argument("--detections", default=None)
    parser.add_argument("--train-split", default=None, help="estimate the per-class parameters from this split")
    parser.add_argument("--train-detections", default=None)
    parser.add_argument("--roi-half-width", type=float, default=54.0)
    parser.add_argument("--raw", action="store_true",
                        help="embedded data: the raw detector files (500 boxes per sample, low-score tail)")
    parser.add_argument("--fast-eval", action="store_true",
                        help="the devkit-exact fast evaluator (nebp_lightning.eval.fast) instead of the devkit")
    parser.add_argument("--no-input-stage", action="store_true",
                        help="feed every box of the file to the trackers (no score threshold, NMS or cap)")
    parser.add_argument("--particles", type=int, nargs="*", default=[100, 1000, 10000])
    parser.add_argument("--backends", nargs="*", default=["particle", "gaussian"], choices=["particle", "gaussian"])
    parser.add_argument("--peers", nargs="*", default=["greedy", "stonesoup"], choices=["greedy", "stonesoup"])
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--repeats", type=int, default=3,
                        help="timed repetitions of each configuration; frames/s is the fastest one's")
    parser.add_argument("--seeds", type=int, default=1,
                        help="Monte Carlo runs (seeds 0..N-1) per particle configuration; the table shows their mean "
                             "AMOTA / AMOTP and the AMOTA range")
    parser.add_argument("--scaling", type=int, nargs="*", default=[10, 50, 100, 200, 500],
                        help="objects per frame of the scaling run (none: skip it)")
    parser.add_argument("--scaling-particles", type=int, default=1000)
    parser.add_argument("--scene-batch", type=int, nargs="*", default=[1],
                        help="our trackers also with this many scenes stepping together (eval.scene_batch); "
                             "one row per value")
    parser.add_argument("--in-process", action="store_true",
                        help="run every configuration in this process (faster start; peak memory is then cumulative)")
    parser.add_argument("--out", default="outputs/bench")
    args = parser.parse_args(argv)

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    machine = {"cpus": os.cpu_count(), "torch": torch.__version__, "threads": args.threads, "repeats": args.repeats,
               "python": platform.python_version(), "load_before": [round(v, 2) for v in os.getloadavg()]}
    paths = load_data(args)
    run = (lambda fn, *a: fn(*a)) if args.in_process else in_child
    machine["isolated_processes"] = not args.in_process
    stage_cfg = {"enabled": False} if args.no_input_stage else input_stage_defaults()
    estimated, stage = estimated_params(paths, {"estimate": True}, out, stage_cfg)
    params = build_class_params(tracker_defaults(paths.roi_half_width), estimated=estimated)
    source = NuScenesSource(paths.dataroot, paths.version, paths.split, paths.detections, paths.roi_half_width,
                            stage)
    scenes = [(token, source.frames(token)) for token in source.scene_tokens]
    print(f"{len(scenes)} scenes, {sum(len(f) for _, f in scenes)} frames of split {paths.split!r} "
          f"({paths.dataroot}); torch threads {args.threads}", flush=True)

    configs = []
    for backend in args.backends:
        for particles, batch in itertools.product(args.particles if backend == "particle" else [None],
                                                  args.scene_batch):
            name = (f"{backend}-{particles}" if particles else backend) + (f"-sb{batch}" if batch > 1 else "")
            label = f"BP {backend}" + (f" {particles} particles" if particles else "") \
                + (f", {batch} scenes per step" if batch > 1 else "")
            seeds = range(args.seeds) if backend == "particle" and args.seeds > 1 else [0]
            for seed in seeds:
                configs.append({"name": f"{name}-seed{seed}" if len(seeds) > 1 else name, "group": name,
                                "label": label, "tracker": "ours", "backend": backend, "particles": particles or 1,
                                "seed": seed, "threads": args.threads, "repeats": args.repeats,
                                "scene_batch": batch})
    notes = []
    for peer in args.peers:
        if peer == "stonesoup":
            try:
                import stonesoup  # noqa: F401
            except ImportError:
                notes.append("stonesoup not installed (pip install 'nebp-lightning[bench]'): peer skipped")
                print(notes[-1], flush=True)
                continue
        label = {"greedy": "greedy NN (baseline, CenterPoint style)", "stonesoup": "Stone Soup KF + JPDA"}[peer]
        configs.append({"name": peer, "label": label, "tracker": peer, "backend": None, "particles": None,
                        "threads": args.threads, "repeats": args.repeats})

    rows = []
    for config in configs:
        seeded = config.get("group", config["name"]) != config["name"]
        print(f"tracking: {config['label']}" + (f", seed {config['seed']}" if seeded else ""), flush=True)
        result = run(run_configuration, config, scenes, params, str(out))
        rows.append({**config, **result})
    if scenes and source.has_annotations:
        for row in rows:
            metrics = evaluate_tracking(row["submission"], paths.dataroot, paths.version, paths.split,
                                        Path(row["submission"]).parent, fast=args.fast_eval, nusc=source.nusc)
            row.update({k: metrics[k] for k in ("amota", "amotp", "mota", "ids", "recall")})
            print(f"evaluated: {row['name']}: AMOTA {row['amota']:.3f}", flush=True)
    else:
        for row in rows:
            row.update({"amota": float("nan"), "amotp": float("nan"), "mota": float("nan"), "ids": -1, "recall": float("nan")})

    runs, rows = rows, seed_summaries(rows)

    scaling = []
    for num_objects in args.scaling:
        for backend in args.backends:
            scaling.append(run(scaling_run, num_objects, backend, args.scaling_particles, args.threads))
            print(f"scaling: {num_objects} objects, {backend}: {scaling[-1]['ms_median']:.2f} ms/frame", flush=True)

    ours = [r for r in rows if r["tracker"] == "ours" and r["backend"] == "particle"]
    reference = max(ours, key=lambda r: r["particles"]) if ours else (rows[0] if rows else None)
    machine["load_after"] = [round(v, 2) for v in os.getloadavg()]
    report = {"machine": machine, "data": {"dataroot": str(paths.dataroot), "version": paths.version,
                                           "split": paths.split, "detections": str(paths.detections),
                                           "input_stage": stage.as_dict() if stage else None, "scenes": len(scenes),
                                           "frames": sum(len(f) for _, f in scenes)},
              "class_params": {k: asdict(v) for k, v in params.items()}, "rows": rows,
              "reference": reference["name"] if reference else None, "scaling": scaling, "notes": notes,
              "runs": runs if len(runs) > len(rows) else []}
    write_json(out / "bench.json", report)
    text = markdown(rows, reference, scaling, machine)
    (out / "bench.md").write_text(text)
    print(text)
    return report


if __name__ == "__main__":
    main(sys.argv[1:])
