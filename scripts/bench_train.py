"""Benchmark NEBP+ training: frames per second of the training loop (the BP unroll with the networks, the
losses L_A and L_F, backward and the optimizer step; all classes of a frame count as one frame), per
tracker backend, on the embedded train split (or any data config), and optionally the profile of what
dominates.

    python scripts/bench_train.py                                        # Gaussian and 10^3 particles
    python scripts/bench_train.py --backends gaussian --windows 40 --profile 25
    python scripts/bench_train.py --overrides data.bev=none model.networks.affinity=null

Each backend runs `--windows` training windows after `--warmup` windows (Lightning fit, one epoch, no
validation), timed by a callback around each training batch; the set-up (estimation, frame building) is not
timed. The first epoch also builds and caches each frame's tensors and BEV patches, so `--epochs 2` shows
the cost of a later epoch as well. Writes `bench_train.json` into --out and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import os
import pstats
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


class BatchTimer:
    """Lightning callback: seconds and frames of every training batch after the warm-up."""

    def __init__(self, warmup: int, profile: cProfile.Profile | None = None) -> None:
        self.warmup, self.profile = warmup, profile
        self.seconds: list[float] = []
        self.frames: list[int] = []
        self.epochs: list[int] = []
        self._start = 0.0

    def callback(self):
        from lightning.pytorch.callbacks import Callback

        timer = self

        class _Timer(Callback):
            def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
                if trainer.global_step >= timer.warmup and timer.profile is not None:
                    timer.profile.enable()
                timer._start = time.perf_counter()

            def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx):
                elapsed = time.perf_counter() - timer._start
                if timer.profile is not None:
                    timer.profile.disable()
                if trainer.global_step > timer.warmup:  # global_step counts the optimizer step just taken
                    timer.seconds.append(elapsed)
                    timer.frames.append(len(batch.frames))
                    timer.epochs.append(trainer.current_epoch)

        return _Timer()


def compose_train(overrides: list[str], out_dir: Path):
    from hydra import compose, initialize_config_dir

    import nebp_lightning.commands  # noqa: F401  (registers the config resolvers)
    from nebp_lightning.cli import CONFIG_DIR

    with initialize_config_dir(config_dir=str(CONFIG_DIR), version_base="1.3"):
        return compose("train", overrides=[f"paths.output_dir={out_dir}", f"paths.root_dir={ROOT}",
                                           "progress=false", *overrides])


def bench_backend(backend: str, args, out_dir: Path) -> dict:
    import lightning

    from nebp_lightning.cli import build_training

    overrides = ["experiment=nebp_plus", f"tracker={backend}", "logger=none", *args.overrides]
    if backend == "particle":
        overrides.append(f"tracker.params.num_particles={args.particles}")
    cfg = compose_train(overrides, out_dir / backend)
    torch.set_num_threads(args.threads)
    datamodule, model, _, _, _ = build_training(cfg, out_dir / backend)
    profile = cProfile.Profile() if args.profile else None
    timer = BatchTimer(args.warmup, profile)
    trainer = lightning.Trainer(accelerator="cpu", devices=1, max_epochs=args.epochs,
                                limit_train_batches=args.warmup + args.windows, limit_val_batches=0,
                                num_sanity_val_steps=0, logger=False, enable_checkpointing=False,
                                enable_progress_bar=False, enable_model_summary=False, callbacks=[timer.callback()])
    trainer.fit(model, datamodule=datamodule)
    frames, seconds = sum(timer.frames), sum(timer.seconds)
    result = {"backend": backend, "particles": args.particles if backend == "particle" else None,
              "windows": len(timer.seconds), "frames": frames, "seconds": seconds,
              "frames_per_second": frames / seconds if seconds else float("nan")}
    for epoch in sorted(set(timer.epochs)):
        f = sum(n for n, e in zip(timer.frames, timer.epochs) if e == epoch)
        s = sum(t for t, e in zip(timer.seconds, timer.epochs) if e == epoch)
        result[f"frames_per_second_epoch_{epoch}"] = f / s if s else float("nan")
    if profile is not None:
        text = io.StringIO()
        pstats.Stats(profile, stream=text).sort_stats("cumulative").print_stats(args.profile)
        result["profile"] = text.getvalue()
    return result


def main(argv: list[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--backends", nargs="*", default=["gaussian", "particle"], choices=["gaussian", "particle"])
    parser.add_argument("--particles", type=int, default=1000)
    parser.add_argument("--windows", type=int, default=20, help="timed training windows per epoch")
    parser.add_argument("--warmup", type=int, default=2, help="untimed windows first")
    parser.add_argument("--epochs", type=int, default=1)
    parser.add_argument("--threads", type=int, default=1, help="torch intra-op threads")
    parser.add_argument("--profile", type=int, default=0, help="print the top N functions (cumulative time)")
    parser.add_argument("--overrides", nargs="*", default=[], help="Hydra overrides of train.py")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    os.environ.setdefault("MPLBACKEND", "Agg")
    out = args.out or Path(tempfile.mkdtemp(prefix="bench_train_"))
    out.mkdir(parents=True, exist_ok=True)
    results = [bench_backend(backend, args, out) for backend in args.backends]
    load = os.getloadavg()
    lines = [f"torch {torch.__version__}, {args.threads} thread(s), {os.cpu_count()} CPUs, load average "
             f"{load[0]:.1f}", "", "| backend | particles | windows | frames | frames/s |", "|---|---|---|---|---|"]
    for r in results:
        lines.append(f"| {r['backend']} | {r['particles'] or ''} | {r['windows']} | {r['frames']} | "
                     f"{r['frames_per_second']:.1f} |")
    table = "\n".join(lines)
    (out / "bench_train.json").write_text(json.dumps(results, indent=1))
    print(table)
    for r in results:
        if "profile" in r:
            print(f"\nprofile, {r['backend']}:\n{r['profile']}")
    print(f"results in {out}", file=sys.stderr)
    return results


if __name__ == "__main__":
    main()
