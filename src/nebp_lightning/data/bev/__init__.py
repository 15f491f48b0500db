"""Bird's-eye-view (BEV) feature patches: the shape and heat features of paper Sec. III-B (eqs. D1, D2).

The detector backbone's BEV feature map (C_s shape channels) and heat map (C_h channels) are sampled in a
square patch of S x S cells around query positions (a PO's previous estimate, a measurement's position).
- `source`: the BevSource interface and patch layout, NoBev, the PatchCache, class-aligned heat;
- `maps`: exported maps, one `.npz` per sample (MapBev, write_map);
- `synthetic`: the synthetic world's maps, rendered on demand (SyntheticBev);
- `store`, `store_writer`: a split's maps, written once, only the cells the patches can read (BevStore,
  BevStoreWriter);
- `positions`: where the networks will query each sample (the store's positions, detection_positions);
- `export`: a detector backbone's maps of every LiDAR sweep of nuScenes splits into a store (scripts/export_bev.py);
- `standin`: a randomly initialised stand-in for such a backbone (StandInBackbone).
"""

from nebp_lightning.data.bev.maps import MapBev, write_map
from nebp_lightning.data.bev.positions import detection_positions, file_positions
from nebp_lightning.data.bev.source import (
                                            CPU,
                                            DEFAULT_HEAT_LAYOUT,
                                            HEAT_CHANNELS,
                                            HEAT_GROUP,
                                            SHAPE_CHANNELS,
                                            BevMapError,
                                            BevSource,
                                            NoBev,
                                            PatchCache,
                                            aligned_channels,
                                            class_aligned_heat,
                                            synthetic_heat_layout,
)
from nebp_lightning.data.bev.store import BevStore, BevStoreError, coverage_mask, is_bev_store
from nebp_lightning.data.bev.store_writer import BevStoreWriter, convert_map_folder
from nebp_lightning.data.bev.synthetic import SyntheticBev

__all__ = ["CPU", "DEFAULT_HEAT_LAYOUT", "HEAT_CHANNELS", "HEAT_GROUP", "SHAPE_CHANNELS", "BevMapError", "BevSource",
           "MapBev", "NoBev", "PatchCache", "SyntheticBev", "aligned_channels", "class_aligned_heat",
           "synthetic_heat_layout", "write_map"]
__all__ += ["BevStore", "BevStoreError", "BevStoreWriter", "convert_map_folder", "coverage_mask", "detection_positions",
            "file_positions", "is_bev_store"]
