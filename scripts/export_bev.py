"""Run a detector's frozen backbone and head on every LiDAR sweep of nuScenes splits and write the BEV store
`data.bev=STORE` reads (`nebp_lightning.data.bev.export`; the whole recipe: docs/real-data.md).

    python scripts/export_bev.py --dataroot /data/nuscenes --version v1.0-trainval --split train val \
        --detections centerpoint_train.json centerpoint_val.json --backbone my_package.bev:centerpoint \
        --checkpoint backbone.pth --store /data/bev/centerpoint.store --device cuda \
        [--params OUT/class_params.yaml] [--margin M] [--sweeps 10]

--backbone pkg.module:factory names a function returning the torch module: called on a sweep, points [N, 5]
float32 in the LIDAR_TOP sensor frame, it returns (feature_map [C_s, H, W], heat_map [C_h, H, W]); the grid
(resolution, the sensor-frame x, y of cell [0, 0]'s centre) comes from its `resolution` and `origin`
attributes or --resolution / --origin. The store keeps the maps around every detection of --detections that
passes the input stage of --params (a class_params.yaml or tracker_params.yaml; without it every
detection in the ROI, which covers any input stage). Errors in the input end with one line and exit code 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from nebp_lightning.errors import ConfigError, UserError


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--dataroot", type=Path, required=True, help="the nuScenes data root")
    parser.add_argument("--version", required=True, help="the table folder, e.g. v1.0-trainval")
    parser.add_argument("--split", nargs="+", required=True,
                        help="split(s): official names or those of <dataroot>/<version>/splits.json")
    parser.add_argument("--detections", nargs="+", type=Path, required=True,
                        help="the detector's results JSON, one per split (or one for all)")
    parser.add_argument("--backbone", required=True, help="pkg.module:factory returning the torch module")
    parser.add_argument("--checkpoint", type=Path, default=None, help="a state dict for the module")
    parser.add_argument("--store", type=Path, required=True, help="the BEV store to write")
    parser.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto")
    parser.add_argument("--margin", type=float, default=None,
                        help="metres of map kept around each detection beyond its patch (default: the store's)")
    parser.add_argument("--params", type=Path, default=None,
                        help="class_params.yaml / tracker_params.yaml: its input_stage decides the covered boxes")
    parser.add_argument("--roi-half-width", type=float, default=54.0, help="detections beyond it are dropped (m)")
    parser.add_argument("--resolution", type=float, default=None, help="m per cell (default: the module's)")
    parser.add_argument("--origin", type=float, nargs=2, default=None, metavar=("X", "Y"),
                        help="sensor-frame x, y of cell [0, 0]'s centre (default: the module's)")
    parser.add_argument("--heat-layout", default=None,
                        help="comma-separated name of each heat channel, e.g. car,truck,...  (default: the module's)")
    parser.add_argument("--sweeps", type=int, default=1,
                        help="LiDAR sweeps per sample (>1: earlier sweeps added, 5th column the time lag)")
    parser.add_argument("--patch-size", type=int, default=8, help="S of the S x S patches the networks read")
    parser.add_argument("--patch-resolution", type=float, default=0.5, help="m per patch cell")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    return parser.parse_args(argv)


def open_sources(args: argparse.Namespace) -> list:
    from nebp_lightning.bp.params import load_class_params
    from nebp_lightning.data.input_stage import INPUT_STAGE_KEY, InputStage
    from nebp_lightning.data.nuscenes import NuScenesSource

    detections = args.detections
    if len(detections) not in (1, len(args.split)):
        raise ConfigError(f"--detections: give one file per split ({len(args.split)}) or one for all, "
                          f"got {len(detections)}")
    stage = None
    if args.params is not None:
        values = load_class_params(args.params).get(INPUT_STAGE_KEY)
        if values is None:
            raise ConfigError(f"{args.params}: no {INPUT_STAGE_KEY!r} section (write one with eval.py or "
                              f"train.py and data.train_split)")
        stage = InputStage.from_mapping(values)
    return [NuScenesSource(args.dataroot, args.version, split, detections[min(k, len(detections) - 1)],
                           args.roi_half_width, stage, progress=not args.no_progress)
            for k, split in enumerate(args.split)]


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    from nebp_lightning.data.bev.export import export, load_backbone, module_geometry
    from nebp_lightning.device import resolve_device

    try:
        if args.sweeps < 1:
            raise ConfigError(f"--sweeps must be at least 1, got {args.sweeps}")
        device = resolve_device(args.device, key="--device")
        module = load_backbone(args.backbone, args.checkpoint)
        geometry = module_geometry(module, args.resolution, tuple(args.origin) if args.origin else None)
        layout = tuple(name.strip() for name in args.heat_layout.split(",")) if args.heat_layout else None
        sources = open_sources(args)
        store = export(sources, module, args.store, geometry, device, args.margin, args.patch_size,
                       args.patch_resolution, layout, args.sweeps, progress=not args.no_progress)
    except UserError as err:
        print(f"Error: {err}", file=sys.stderr)
        return 2
    print(f"BEV store: {store}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
