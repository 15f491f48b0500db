"""Benchmark one BP tracker step: POs x measurements x particles -> milliseconds (median of repeats).

    python scripts/bench_step.py --pos 50 --measurements 50 --particles 1000 10000
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from nebp_lightning.bp import ClassParams, ClassTracker


def bench(num_pos: int, num_meas: int, num_particles: int, repeats: int, seed: int = 0) -> float:
    g = torch.Generator().manual_seed(seed)
    params = ClassParams(num_particles=num_particles, prune_threshold=1e-12, declare_threshold=0.5)
    xy = (torch.rand(num_pos, 2, generator=g, dtype=torch.float64) - 0.5) * 100.0
    z0 = torch.cat([xy, torch.randn(num_pos, 2, generator=g, dtype=torch.float64)], 1)
    times = []
    for r in range(repeats):
        tracker = ClassTracker(params, seed=seed)
        tracker.step(z0, 0.0)
        tracker.pos = tracker.pos.select(torch.arange(min(num_pos, len(tracker.pos))))
        z = z0[:num_meas].clone()
        z[:, :2] += z[:, 2:] * 0.5 + 0.3 * torch.randn(z.shape[0], 2, generator=g, dtype=torch.float64)
        start = time.perf_counter()
        tracker.step(z, 0.5)
        times.append(time.perf_counter() - start)
    return statistics.median(times) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pos", type=int, nargs="+", default=[10, 50])
    parser.add_argument("--measurements", type=int, default=None, help="default: as many as POs")
    parser.add_argument("--particles", type=int, nargs="+", default=[1000, 10000])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    print(f"{'POs':>5} {'meas':>5} {'particles':>9} {'ms/step':>9}")
    for num_pos in args.pos:
        for num_particles in args.particles:
            num_meas = args.measurements or num_pos
            ms = bench(num_pos, num_meas, num_particles, args.repeats)
            print(f"{num_pos:>5} {num_meas:>5} {num_particles:>9} {ms:>9.2f}")


if __name__ == "__main__":
    main()
