"""How far the previous estimates that the NEBP+ networks read (eq. D1) lie from the positions a BEV store keeps
its cells around (`detection_positions`): the share within each margin, to choose a store's --margin
(docs/bev-store.md).

    python scripts/bev_query_coverage.py [--scenes 3]                    # a small synthetic world
    python scripts/bev_query_coverage.py --dataroot ROOT --version VERSION --split SPLIT --detections JSON \\
        [--params class_params.yaml]

Runs BP (tracker=--backend with the per-class values and the input stage of --params, else the config's
defaults) over the split's scenes and records, at every step, where the enhancer reads the previous sample's
maps: the previous estimate of every legacy PO gated with a measurement. Prints, per margin, the share of them
within the margin, in x and in y, of one of the previous sample's positions, with the next sample's detections
among the positions (`next_sample=True`, what stores are written with) and without, for every such PO and for
those with existence above 0.5.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

from nebp_lightning.bp.params import load_class_params
from nebp_lightning.cli import configured_tracker, tracker_config
from nebp_lightning.data.bev.positions import frame_positions
from nebp_lightning.data.input_stage import INPUT_STAGE_KEY, InputStage
from nebp_lightning.data.nuscenes import NuScenesSource
from nebp_lightning.errors import ConfigError, UserError
from nebp_lightning.lit.enhancer import FrameHooks

MARGINS = (0.0, 0.25, 0.5, 0.75, 1.0, 1.5, 2.0, 3.0)


def open_source(args: argparse.Namespace, work: Path) -> tuple[NuScenesSource, dict]:
    """(the split, the per-class values of --params) from the arguments; a synthetic world without --dataroot."""
    values = load_class_params(args.params) if args.params else {}
    stage = InputStage.from_mapping(values.pop(INPUT_STAGE_KEY)) if INPUT_STAGE_KEY in values else None
    values = {name: v for name, v in values.items() if name not in ("output_policy", "tuning")}
    if args.dataroot is None:
        from nebp_lightning.data.synthetic import VAL_SPLIT, SyntheticConfig, detections_path, ensure_dataset

        config = SyntheticConfig(num_train_scenes=0, num_val_scenes=args.scenes, num_test_scenes=0,
                                 scene_seconds=args.scene_seconds)
        root = ensure_dataset(config, work / "synthetic")
        return NuScenesSource(root, config.version, VAL_SPLIT, detections_path(root, VAL_SPLIT), input_stage=stage,
                              progress=False), values
    if args.split is None or args.detections is None:
        raise ConfigError("--dataroot needs --split and --detections")
    return NuScenesSource(args.dataroot, args.version, args.split, args.detections, args.roi_half_width, stage), values


def query_distances(source: NuScenesSource, tracker_cfg: dict, values: dict, seed: int) -> np.ndarray:
    """[Q, 3]: for every PO query of eq. D1, its distance (max of |dx|, |dy|) to the nearest position of the
    previous sample with and without the next sample's detections, and the PO's existence."""
    rows = []
    for scene in source.scene_tokens:
        frames = source.frames(scene)
        with_next, own = frame_positions(frames, True), frame_positions(frames, False)
        tracker = configured_tracker(tracker_cfg, values, seed)
        previous = None
        for frame in frames:
            queries = []

            def prepare(contexts, queries=queries):
                for ctx in contexts.values():
                    gated = torch.nonzero(ctx.pair_mask.any(1)).squeeze(1)
                    queries.append(torch.cat([ctx.legacy.estimate[gated, :2], ctx.legacy.existence[gated, None]], 1)
                                   .detach().double().cpu().numpy())

            hooks = FrameHooks({name: (lambda ctx: (ctx.messages.beta, ctx.xi)) for name in frame.detections}, prepare)
            tracker.step(frame.detections, frame.timestamp, frame.ego_xy, hooks)
            if previous is not None and queries:
                q = np.concatenate(queries)
                near = [np.abs(q[:, None, :2] - p[None]).max(-1).min(1) if len(p) else np.full(len(q), np.inf)
                        for p in (with_next[previous], own[previous])]
                rows.append(np.stack([*near, q[:, 2]], 1))
            previous = frame.sample_token
    return np.concatenate(rows) if rows else np.zeros((0, 3))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--scenes", type=int, default=3, help="synthetic validation scenes (without --dataroot)")
    parser.add_argument("--scene-seconds", type=float, default=20.0, help="their length")
    parser.add_argument("--dataroot", type=Path, default=None)
    parser.add_argument("--version", default="v1.0-trainval")
    parser.add_argument("--split", default=None)
    parser.add_argument("--detections", type=Path, default=None)
    parser.add_argument("--params", type=Path, default=None, help="class_params.yaml: BP's values, the input stage")
    parser.add_argument("--backend", default="gaussian", choices=("gaussian", "particle"))
    parser.add_argument("--roi-half-width", type=float, default=54.0)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as work:
        try:
            source, values = open_source(args, Path(work))
            tracker_cfg = tracker_config(args.backend, args.roi_half_width)
            distances = query_distances(source, tracker_cfg, values, args.seed)
        except UserError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
    print(f"PO queries (eq. D1): {len(distances)}, of POs with existence > 0.5: {int((distances[:, 2] > 0.5).sum())}")
    print(f"{'margin (m)':>10}  {'all, next sample':>17}  {'all, own only':>14}  {'p > 0.5, next':>14}  "
          f"{'p > 0.5, own':>13}")
    established = distances[:, 2] > 0.5
    for m in MARGINS:
        shares = [np.mean(distances[sel, col] <= m) if sel.any() else float("nan")
                  for sel in (np.ones(len(distances), bool), established) for col in (0, 1)]
        print(f"{m:>10.2f}  {shares[0]:>17.3f}  {shares[1]:>14.3f}  {shares[2]:>14.3f}  {shares[3]:>13.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
