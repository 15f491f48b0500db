"""NEBP+ at nuScenes size: data set, BEV store, one training epoch and an evaluation, with wall time and peak memory.

    python scripts/bench_nuscenes_scale.py                                   # 700 training x 150 validation scenes
    python scripts/bench_nuscenes_scale.py --train-scenes 70 --val-scenes 15 --out outputs/bench_nuscenes_small

The embedded world is generated with nuScenes' split sizes (40 samples a scene) and the raw detector files (500
boxes per sample), its BEV maps at a real detector's width (default 256 feature + 10 heat channels, 180 x 180
cells of 0.6 m around the LIDAR_TOP sensor, as CenterPoint and FocalFormer3D give on nuScenes). The stages, each
timed, in a fresh process where its peak memory matters:
1. generate the data set (cached like every synthetic data set);
2. write one BEV store for the training and validation splits (`BevStoreWriter`, cells kept around the
   detections after the input stage estimated on the training split); each sample's maps are rendered by
   `SyntheticBev` at the cells the store keeps (the rest would be dropped by the writer anyway);
3. read rate of the store: random samples, the patches at all their positions;
4. one training epoch of `train.py experiment=nebp_plus` (Gaussian backend) reading the store;
5. `eval.py` with the epoch's checkpoint on the validation split (fast evaluator).
Writes `nuscenes_scale.json` and `nuscenes_scale.md` into --out; `--skip` leaves stages out (their results of
an earlier run in --out are kept).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
STAGES = ("generate", "store", "read", "train", "eval")


def data_overrides(args) -> list[str]:
    """The data config of this benchmark as train.py / eval.py overrides."""
    return ["data=synthetic", "data.raw_detections=true", f"data.synthetic.num_train_scenes={args.train_scenes}",
            f"data.synthetic.num_val_scenes={args.val_scenes}", "data.synthetic.num_test_scenes=1",
            "data.test_split=null", f"data.synthetic.bev_shape_channels={args.shape_channels}",
            f"data.synthetic.bev_heat_channels={args.heat_channels}"]


def data_config(args) -> dict:
    return {"kind": "synthetic", "raw_detections": True, "split": "synth_val", "test_split": None,
            "synthetic": {"num_train_scenes": args.train_scenes, "num_val_scenes": args.val_scenes,
                          "num_test_scenes": 1, "bev_shape_channels": args.shape_channels,
                          "bev_heat_channels": args.heat_channels}}


def peak_mb(who: int = resource.RUSAGE_SELF) -> float:
    return resource.getrusage(who).ru_maxrss / 1024.0


def generate(args) -> dict:
    from nebp_lightning.data.resolve import resolve_data

    start = time.perf_counter()
    paths = resolve_data(data_config(args))
    return {"seconds": time.perf_counter() - start, "peak_mb": peak_mb(), "dataroot": str(paths.dataroot),
            "train_detections_mb": paths.train_detections.stat().st_size / 1e6,
            "val_detections_mb": paths.detections.stat().st_size / 1e6}


def rendered_maps(bev, token: str, mask, origin, yaw: float, resolution: float):
    """(feature map, heat map) float16 of the sample on the store's grid: SyntheticBev's values at the kept
    cells, zeros elsewhere."""
    import numpy as np

    height, width = mask.shape
    rows, cols = np.nonzero(mask)
    u = np.array([np.cos(yaw), np.sin(yaw)])
    v = np.array([-np.sin(yaw), np.cos(yaw)])
    points = np.asarray(origin) + resolution * (cols[:, None] * u + rows[:, None] * v)
    shape, heat = bev.values_at(token, points)
    feature_map = np.zeros((shape.shape[1], height, width), dtype=np.float16)
    heat_map = np.zeros((heat.shape[1], height, width), dtype=np.float16)
    feature_map[:, rows, cols] = shape.numpy().T
    heat_map[:, rows, cols] = heat.numpy().T
    return feature_map, heat_map


def write_store(args) -> dict:
    import yaml

    from nebp_lightning.cli import CONFIG_DIR, estimated_params, tracker_config
    from nebp_lightning.data.bev import BevStoreWriter, SyntheticBev, coverage_mask, detection_positions
    from nebp_lightning.data.bev.export import MapGeometry, global_geometry, sensor_pose
    from nebp_lightning.data.nuscenes import NuScenesSource
    from nebp_lightning.data.resolve import resolve_data
    from nebp_lightning.progress import bar

    start = time.perf_counter()
    paths = resolve_data(data_config(args))
    out = Path(args.out)
    stage_cfg = yaml.safe_load((CONFIG_DIR / "input_stage" / "default.yaml").read_text())
    _, stage = estimated_params(paths, tracker_config("gaussian", paths.roi_half_width), out / "estimate", stage_cfg)
    half = (args.cells - 1) / 2 * args.resolution
    geometry = MapGeometry(args.resolution, (-half, -half))
    bev = SyntheticBev(paths.dataroot)
    store = out / "bev.store"
    if store.exists():
        import shutil

        shutil.rmtree(store)
    sources = [NuScenesSource(paths.dataroot, paths.version, split, detections, paths.roi_half_width, stage)
               for split, detections in ((paths.train_split, paths.train_detections), (paths.split, paths.detections))]
    positions = {token: xy for source in sources for token, xy in detection_positions(source).items()}
    with BevStoreWriter(store, positions=positions, heat_layout=bev.heat_layout) as writer:
        for source in sources:
            nusc = source.nusc
            for token in bar(source.sample_tokens(), f"BEV store: split {source.split}", unit="sample"):
                record = nusc.get("sample_data", nusc.get("sample", token)["data"]["LIDAR_TOP"])
                origin, yaw = global_geometry(geometry, *sensor_pose(nusc, record))
                mask = coverage_mask(args.cells, args.cells, args.resolution, origin, yaw, positions[token],
                                     writer.reach)
                feature_map, heat_map = rendered_maps(bev, token, mask, origin, yaw, args.resolution)
                writer.add(token, feature_map, heat_map, args.resolution, origin, yaw)
    samples = len(positions)
    boxes = sum(len(xy) for xy in positions.values())
    size = sum(f.stat().st_size for f in store.iterdir())
    return {"seconds": time.perf_counter() - start, "peak_mb": peak_mb(), "samples": samples,
            "positions_per_sample": boxes / max(samples, 1), "store_bytes": size,
            "bytes_per_sample": size / max(samples, 1), "path": str(store),
            "nuscenes_trainval_gb": size / max(samples, 1) * 34149 / 1e9,
            "seconds_per_sample": (time.perf_counter() - start) / max(samples, 1)}


def read_rate(args) -> dict:
    import numpy as np
    import torch

    from nebp_lightning.data.bev import BevStore

    store = BevStore(Path(args.out) / "bev.store", cache_size=1)
    tokens = store.sample_tokens()
    rng = np.random.default_rng(0)
    picks = rng.choice(len(tokens), size=min(args.read_samples, len(tokens)), replace=False)
    queries = 0
    start = time.perf_counter()
    for i in picks:
        sample = store.load(tokens[i])
        xy = torch.as_tensor(sample_positions(sample, rng), dtype=torch.float32)
        store.patches(tokens[i], xy)
        queries += len(xy)
    seconds = time.perf_counter() - start
    return {"samples": len(picks), "seconds": seconds, "samples_per_second": len(picks) / seconds,
            "patches_per_sample": queries / len(picks)}


def sample_positions(sample, rng, count: int = 40):
    """count query centres at cells the sample keeps (rank > its zero row): a query the store covers."""
    import numpy as np

    zero = len(sample.cells)  # the rank of a cell not kept
    rows, cols = np.nonzero(sample.rank[1:-1, 1:-1] != zero)
    pick = rng.choice(len(rows), size=min(count, len(rows)), replace=False)
    u = np.array([np.cos(sample.yaw), np.sin(sample.yaw)])
    v = np.array([-np.sin(sample.yaw), np.cos(sample.yaw)])
    return sample.origin + sample.resolution * (cols[pick, None] * u + rows[pick, None] * v)


def timed_command(command: list[str], log: Path) -> dict:
    """Run command (its output to log); wall seconds and the peak resident memory of the child (GNU time)."""
    start = time.perf_counter()
    with open(log, "w") as f:
        code = subprocess.call(["/usr/bin/time", "-v", *command], stdout=f, stderr=subprocess.STDOUT, cwd=REPO)
    return {"seconds": time.perf_counter() - start, "exit_code": code, **gnu_time(log.read_text()), "log": str(log)}


def gnu_time(text: str) -> dict:
    """Peak resident memory and CPU seconds (user + system) from GNU time's -v report: on a loaded machine the
    CPU time, not the wall time, tells what the run costs on free cores (train.py and eval.py use one thread)."""
    peak = re.search(r"Maximum resident set size \(kbytes\): (\d+)", text)
    cpu = [float(v) for v in re.findall(r"(?:User|System) time \(seconds\): ([\d.]+)", text)]
    return {"peak_mb": int(peak.group(1)) / 1024 if peak else None, "cpu_seconds": sum(cpu) if cpu else None}


def epoch_seconds(log_text: str) -> float | None:
    """The training epoch's elapsed time from the last progress line of epoch 0 (m:ss or h:mm:ss)."""
    times = re.findall(r"Epoch 0: step (\d+)/(\d+), ([\d:]+) elapsed", log_text)
    finished = [t for t in times if t[0] == t[1]]
    if not finished:
        return None
    parts = [int(p) for p in finished[-1][2].split(":")]
    return float(sum(p * 60 ** k for k, p in enumerate(reversed(parts))))


def bev_value(args) -> str:
    """data.bev of the train and eval stages: the store written by the store stage, or (--bev synthetic) the
    synthetic world's maps rendered on demand: the rest of the pipeline's cost without the store's."""
    return str(Path(args.out) / "bev.store") if args.bev == "store" else "synthetic"


def train(args) -> dict:
    out = Path(args.out)
    run = out / "train"
    command = [sys.executable, "train.py", "experiment=nebp_plus", *data_overrides(args),
               f"data.bev={bev_value(args)}", "trainer.max_epochs=1", "eval.fast=true", "logger=none",
               f"hydra.run.dir={run}"]
    result = timed_command(command, out / "train.log")
    result["epoch_seconds"] = epoch_seconds((out / "train.log").read_text())
    if result["epoch_seconds"] and result["cpu_seconds"]:  # the epoch's share of the run's CPU time
        result["epoch_cpu_seconds"] = result["epoch_seconds"] * result["cpu_seconds"] / result["seconds"]
    result["windows"] = args.train_scenes * 40 // 8
    return result


def evaluate(args) -> dict:
    out = Path(args.out)
    checkpoints = sorted((out / "train" / "checkpoints").glob("epoch_*.ckpt"))
    if not checkpoints:
        raise SystemExit(f"no checkpoint under {out / 'train' / 'checkpoints'}: run the train stage first")
    command = [sys.executable, "eval.py", "experiment=nebp_plus", f"ckpt_path={checkpoints[-1]}",
               *data_overrides(args), f"data.bev={bev_value(args)}", "eval.fast=true", "logger=none",
               f"hydra.run.dir={out / 'eval'}"]
    result = timed_command(command, out / "eval.log")
    for name in ("tracking_stats.json", "metrics_summary.json"):
        path = out / "eval" / name
        if path.is_file():
            content = json.loads(path.read_text())
            result[name.split(".")[0]] = {k: content[k] for k in
                                          ("frames", "tracking_seconds", "frames_per_second", "amota", "amotp")
                                          if k in content}
    return result


def markdown(args, results: dict) -> str:
    lines = [f"{args.train_scenes} training and {args.val_scenes} validation scenes x 40 samples, raw detector "
             f"files (500 boxes per sample), BEV maps {args.shape_channels} + {args.heat_channels} channels, "
             f"{args.cells} x {args.cells} cells of {args.resolution} m.", "",
             "| stage | wall time | peak memory | figures |", "|---|---|---|---|"]
    for stage, r in results.items():
        figures = ", ".join(f"{k} {v:.4g}" if isinstance(v, float) else f"{k} {v}" for k, v in r.items()
                            if k not in ("seconds", "peak_mb", "log", "path", "dataroot"))
        peak = f"{r['peak_mb'] / 1024:.2f} GB" if r.get("peak_mb") else "-"
        lines.append(f"| {stage} | {r['seconds'] / 60:.1f} min | {peak} | {figures} |")
    return "\n".join(lines) + "\n"


def _one_thread() -> None:
    import torch

    torch.set_num_threads(1)  # as train.py and eval.py run (torch_threads=1)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--train-scenes", type=int, default=700)
    parser.add_argument("--val-scenes", type=int, default=150)
    parser.add_argument("--shape-channels", type=int, default=256)
    parser.add_argument("--heat-channels", type=int, default=10)
    parser.add_argument("--cells", type=int, default=180)
    parser.add_argument("--resolution", type=float, default=0.6)
    parser.add_argument("--read-samples", type=int, default=2000)
    parser.add_argument("--bev", choices=("store", "synthetic"), default="store")
    parser.add_argument("--skip", nargs="*", choices=STAGES, default=[])
    parser.add_argument("--out", default="outputs/bench_nuscenes")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    summary = out / "nuscenes_scale.json"
    results = json.loads(summary.read_text())["stages"] if summary.is_file() else {}
    run = {"generate": generate, "store": write_store, "read": read_rate, "train": train, "eval": evaluate}
    for stage in STAGES:
        if stage in args.skip:
            continue
        if stage in ("generate", "store", "read"):  # in-process: a child of its own for its peak memory
            from concurrent.futures import ProcessPoolExecutor
            from multiprocessing import get_context

            with ProcessPoolExecutor(1, mp_context=get_context("spawn"), initializer=_one_thread) as pool:
                results[stage] = pool.submit(run[stage], args).result()
        else:
            results[stage] = run[stage](args)
        print(stage, json.dumps(results[stage]), flush=True)
        summary.write_text(json.dumps({"args": vars(args), "load": os.getloadavg(), "stages": results}, indent=2))
    text = markdown(args, results)
    (out / "nuscenes_scale.md").write_text(text)
    print(text)
    return results


if __name__ == "__main__":
    main(sys.argv[1:])
