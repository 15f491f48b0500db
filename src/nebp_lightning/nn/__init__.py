"""The neural architectures in the tracker's loop: NEBP+ (paper Sec. III-B to III-D) and NEBP (Table II), each
assembled from components (nn/base.py)."""

from nebp_lightning.nn.affinity import AffinityNetwork
from nebp_lightning.nn.base import EnhancementNetworks
from nebp_lightning.nn.clutter import ClutterNetwork
from nebp_lightning.nn.encoder import BevEncoder, BevInputs
from nebp_lightning.nn.enhancement import enhance_messages, enhancement_factor, normalise_beta
from nebp_lightning.nn.false_alarm import FalseAlarmNetwork
from nebp_lightning.nn.features import MeasurementFeatures, PoFeatures
from nebp_lightning.nn.losses import AffinityLoss, FalseAlarmLoss, affinity_loss, false_alarm_loss
from nebp_lightning.nn.mlp import mlp
from nebp_lightning.nn.nebp import Gnn, NebpFalseAlarm, NebpNetworks
from nebp_lightning.nn.nebp_plus import TABLE_II_ROWS, Enhanced, NebpPlusNetworks

__all__ = [
    "AffinityLoss", "AffinityNetwork", "BevEncoder", "BevInputs", "ClutterNetwork", "Enhanced", "EnhancementNetworks",
    "FalseAlarmLoss", "FalseAlarmNetwork", "Gnn", "MeasurementFeatures", "NebpFalseAlarm", "NebpNetworks",
    "NebpPlusNetworks", "PoFeatures", "TABLE_II_ROWS", "affinity_loss", "enhance_messages", "enhancement_factor",
    "false_alarm_loss", "mlp", "normalise_beta",
]
