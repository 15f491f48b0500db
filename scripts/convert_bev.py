"""Convert a per-sample BEV map folder (`<sample_token>.npz`, data/bev/maps.py) into a BEV store
(data/bev/store.py, docs/bev-store.md), with a progress bar.

    python scripts/convert_bev.py --maps DIR --store PATH                      # whole maps, every file
    python scripts/convert_bev.py --maps DIR --store PATH --detections JSON \\
        [--dataroot ROOT --version VERSION --split SPLIT] [--params class_params.yaml] [--margin M]

With --detections the store keeps, for each sample of the file (or of --split), the cells that patches
within --margin metres of its detections can read: the detections after the input stage of --params (a
class_params.yaml written by train.py or eval.py; none: every box). With --dataroot and --split they are
the frames the tracker sees (`detection_positions`: inside the ROI, plus the next sample's detections moved
back by their velocity); without, every box of the file (`file_positions`). Exit code 2 with one line on bad
input; nothing is written then.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from nebp_lightning.bp.params import load_class_params
from nebp_lightning.data.bev.positions import detection_positions, file_positions
from nebp_lightning.data.bev.store import DEFAULT_MARGIN
from nebp_lightning.data.bev.store_writer import convert_map_folder
from nebp_lightning.data.input_stage import INPUT_STAGE_KEY, InputStage
from nebp_lightning.errors import ConfigError, UserError


def input_stage(params: Path | None) -> InputStage | None:
    """The input stage a class_params.yaml holds (None without a file); a ConfigError if it holds none."""
    if params is None:
        return None
    values = load_class_params(params).get(INPUT_STAGE_KEY)
    if values is None:
        raise ConfigError(f"{params}: no {INPUT_STAGE_KEY!r} section (write it with train.py or eval.py)")
    return InputStage.from_mapping(values)


def positions(args: argparse.Namespace):
    """{sample_token: [N, 2]} from the arguments, None for whole maps."""
    if args.detections is None:
        if args.dataroot or args.split or args.params:
            raise ConfigError("--dataroot, --split and --params need --detections")
        return None
    stage = input_stage(args.params)
    if args.dataroot is None:
        if args.split is not None:
            raise ConfigError("--split needs --dataroot")
        return file_positions(args.detections, stage)
    if args.split is None:
        raise ConfigError("--dataroot needs --split (the split the detections are of)")
    from nebp_lightning.data.nuscenes import NuScenesSource

    source = NuScenesSource(args.dataroot, args.version, args.split, args.detections, args.roi_half_width, stage)
    return detection_positions(source, next_sample=args.next_sample)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--maps", type=Path, required=True, help="folder of <sample_token>.npz maps")
    parser.add_argument("--store", type=Path, required=True, help="the store to write (must not exist)")
    parser.add_argument("--detections", type=Path, default=None, help="detection-results JSON: keep the cells "
                        "around its detections only (default: whole maps)")
    parser.add_argument("--margin", type=float, default=DEFAULT_MARGIN, help="metres around a detection that a "
                        f"patch centre may lie and still read the full map (default {DEFAULT_MARGIN})")
    parser.add_argument("--params", type=Path, default=None, help="class_params.yaml with the input stage")
    parser.add_argument("--dataroot", type=Path, default=None, help="nuScenes-format data root of the detections")
    parser.add_argument("--version", default="v1.0-trainval", help="its table folder (default v1.0-trainval)")
    parser.add_argument("--split", default=None, help="the split of the detections (with --dataroot)")
    parser.add_argument("--roi-half-width", type=float, default=54.0, help="the tracker's ROI (data.roi_half_width)")
    parser.add_argument("--next-sample", action=argparse.BooleanOptionalAction, default=True,
                        help="also keep the next sample's detections moved back (with --dataroot; default on)")
    parser.add_argument("--patch-size", type=int, default=8, help="patch side in cells (default 8)")
    parser.add_argument("--patch-resolution", type=float, default=0.5, help="patch cell size in m (default 0.5)")
    args = parser.parse_args(argv)
    try:
        store = convert_map_folder(args.maps, args.store, positions(args), args.margin, args.patch_size,
                                   args.patch_resolution)
    except UserError as err:
        print(f"Error: {err}", file=sys.stderr)
        return 2
    print(f"BEV store: {store}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
