"""Benchmark of the BEV feature store (data/bev/store.py, docs/bev-store.md) at a real detector's widths.

Writes a store of N samples with C_s feature + C_h heat channels on an H x H grid (random maps, each sample
its own origin and yaw in the ROI of an ego pose), kept around K query positions per sample spread uniformly
over the map, then prints the store's size per sample (measured, and the docs' formula), the write rate, the
random-access read rate (samples/s, each read the patches of a sample's K positions, in random order, by
--processes processes at once, a share each: the first read of a sample checks its chunk's crc32, a later one
does not) and the
largest difference between the store's patches and the full maps' (MapBev, float32 maps) within the margin.

    python scripts/bench_bev_store.py --samples 300 --positions 40 [--margin 1.0] [--processes 2] [--cold]

--cold evicts the store's cells file from the page cache before reading (posix_fadvise; the file's own pages
only), so the read rate includes the disk; otherwise it is read from memory, as a store smaller than RAM is
after the first epoch. The figures depend on the machine and its load: they belong in notes, not in tests.
"""

from __future__ import annotations

import argparse
import math
import multiprocessing
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from nebp_lightning.data.bev import BevStore, BevStoreWriter, MapBev, write_map
from nebp_lightning.data.bev.store import CELLS, chunk_bytes

NUSCENES_TRAINVAL_SAMPLES = 34_149


def sample_geometry(rng: np.random.Generator, cells: int, resolution: float) -> tuple[np.ndarray, float]:
    """(origin, yaw) of an ego-frame map centred on a random ego pose (origin: the centre of cell [0, 0])."""
    ego, yaw = rng.uniform(-1000.0, 1000.0, size=2), float(rng.uniform(-math.pi, math.pi))
    u, v = np.array([math.cos(yaw), math.sin(yaw)]), np.array([-math.sin(yaw), math.cos(yaw)])
    half = (cells - 1) / 2 * resolution
    return ego - half * (u + v), yaw


def map_positions(rng: np.random.Generator, origin: np.ndarray, yaw: float, count: int, cells: int,
                  resolution: float) -> np.ndarray:
    """[count, 2] global positions spread uniformly over the map."""
    u, v = np.array([math.cos(yaw), math.sin(yaw)]), np.array([-math.sin(yaw), math.cos(yaw)])
    grid = rng.uniform(0, cells - 1, size=(count, 2))
    return origin + resolution * (grid[:, :1] * u + grid[:, 1:] * v)


def read_passes(share: tuple) -> list[tuple[float, float]]:
    """(wall, CPU) seconds to read the patches at each sample's positions, twice over a share of the samples in random
    order, in a fresh BevStore (the first pass checks every chunk's crc32, the second finds them checked)."""
    path, tokens, positions, threads = share
    torch.set_num_threads(threads)
    store = BevStore(path)
    queries = {t: torch.from_numpy(positions[t]) for t in tokens}
    seconds = []
    for _ in range(2):
        start, cpu = time.perf_counter(), time.process_time()
        for token in tokens:
            store.patches(token, queries[token])
        seconds.append((time.perf_counter() - start, time.process_time() - cpu))
    return seconds


def directory_bytes(path: Path) -> int:
    return sum(p.stat().st_size for p in path.iterdir())


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--samples", type=int, default=300)
    parser.add_argument("--positions", type=int, default=40, help="query positions (boxes) per sample, K")
    parser.add_argument("--shape-channels", type=int, default=256)
    parser.add_argument("--heat-channels", type=int, default=10)
    parser.add_argument("--cells", type=int, default=180, help="map side in cells")
    parser.add_argument("--resolution", type=float, default=0.6, help="map cell size in m")
    parser.add_argument("--margin", type=float, default=1.0)
    parser.add_argument("--distinct", type=int, default=8, help="distinct random maps (cycled over the samples)")
    parser.add_argument("--check", type=int, default=4, help="samples compared with the full maps (MapBev)")
    parser.add_argument("--processes", type=int, default=2, help="reading processes, each a share of the samples")
    parser.add_argument("--threads", type=int, default=1, help="torch threads of each reading process")
    parser.add_argument("--cold", action="store_true", help="evict the cells file from the page cache first")
    parser.add_argument("--dir", type=Path, default=None, help="where to write (default: a temporary directory)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    c_s, c_h, n, k = args.shape_channels, args.heat_channels, args.cells, args.positions
    work = Path(tempfile.mkdtemp(prefix="bench_bev_store.", dir=args.dir))
    try:
        maps = [(rng.standard_normal((c_s, n, n), dtype=np.float32),
                 rng.uniform(0.0, 1.0, size=(c_h, n, n)).astype(np.float32)) for _ in range(args.distinct)]
        geometry = {f"sample{i:06d}": sample_geometry(rng, n, args.resolution) for i in range(args.samples)}
        positions = {t: map_positions(rng, *g, k, n, args.resolution) for t, g in geometry.items()}

        start = time.perf_counter()
        with BevStoreWriter(work / "store", positions, margin=args.margin) as writer:
            for i, (token, (origin, yaw)) in enumerate(geometry.items()):
                writer.add(token, *maps[i % len(maps)], args.resolution, origin, yaw)
        write_seconds = time.perf_counter() - start

        store_bytes = directory_bytes(work / "store")
        store = BevStore(work / "store")
        kept = store.index["kept"]
        formula = np.mean([chunk_bytes(n, n, int(c), c_s + c_h) for c in kept])
        per_sample = store_bytes / args.samples
        print(f"store: {args.samples} samples, {c_s} + {c_h} channels, {n} x {n} cells of {args.resolution} m, "
              f"K = {k} positions, margin {args.margin} m")
        print(f"  kept cells per sample: {kept.mean():.0f} of {n * n} ({kept.mean() / (n * n):.1%}), "
              f"{kept.mean() / k:.0f} per position")
        print(f"  size per sample: {per_sample / 1e6:.3f} MB measured, {formula / 1e6:.3f} MB by the formula "
              f"(full map {n * n * (c_s + c_h) * 2 / 1e6:.2f} MB)")
        print(f"  nuScenes trainval ({NUSCENES_TRAINVAL_SAMPLES} samples): "
              f"{per_sample * NUSCENES_TRAINVAL_SAMPLES / 1e9:.1f} GB")
        print(f"  write: {args.samples / write_seconds:.1f} samples/s")

        if args.cold:
            fd = os.open(work / "store" / CELLS, os.O_RDONLY)
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
            os.close(fd)
        order = [str(t) for t in rng.permutation(list(geometry))]
        shares = [(work / "store", order[p::args.processes], positions, args.threads) for p in range(args.processes)]
        with multiprocessing.get_context("fork").Pool(args.processes) as pool:
            seconds = np.array(pool.map(read_passes, shares))  # [processes, passes, (wall, CPU)]
        for name, wall, cpu in zip(("first read (crc32 checked)", "read again (checked before)"),
                                   seconds[:, :, 0].max(0), seconds[:, :, 1].sum(0)):
            print(f"  {name}: {args.samples / wall:.0f} samples/s, {k} patches each ({args.processes} "
                  f"process(es) x {args.threads} torch thread(s){', cold' if args.cold else ''}); CPU "
                  f"{cpu / args.samples * 1e3:.2f} ms a sample, {args.samples / cpu:.0f} samples/s per busy core")
        store = BevStore(work / "store")
        worst, scale = 0.0, 0.0
        for i, token in enumerate(list(geometry)[:args.check]):
            shape, heat = maps[i % len(maps)]
            write_map(work / "maps" / f"{token}.npz", shape, heat, args.resolution, *geometry[token])
        full = MapBev(work / "maps", cache_size=1)
        for i, token in enumerate(list(geometry)[:args.check]):
            query = torch.from_numpy(positions[token] + rng.uniform(-args.margin, args.margin, size=(k, 2)))
            for a, b in zip(store.patches(token, query), full.patches(token, query)):
                worst, scale = max(worst, float((a - b).abs().amax())), max(scale, float(b.abs().amax()))
        print(f"  patches vs full maps within the margin ({args.check} samples): max |error| {worst:.2e} "
              f"(largest |value| {scale:.2f}; float16 rounding of it {scale * 2.0 ** -11:.2e})")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
