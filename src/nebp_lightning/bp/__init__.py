"""Model-based BP multiobject tracking in pure torch (no Lightning, no file I/O)."""

from nebp_lightning.bp.association import association_marginals
from nebp_lightning.bp.gaussian import GaussianClassTracker, GaussianMultiClassTracker
from nebp_lightning.bp.models import ConstantAcceleration, ConstantVelocity, PositionVelocityMeasurement
from nebp_lightning.bp.params import ClassParams, load_class_params
from nebp_lightning.bp.table import ClassTable
from nebp_lightning.bp.po_set import PoSet, Tracks
from nebp_lightning.bp.step import StepContext, bp_step
from nebp_lightning.bp.tracker import ClassTracker, MultiClassTracker

__all__ = [
    "association_marginals", "ClassParams", "load_class_params", "ClassTracker", "MultiClassTracker", "PoSet",
    "StepContext", "Tracks", "ConstantAcceleration", "ConstantVelocity", "PositionVelocityMeasurement",
    "GaussianClassTracker", "GaussianMultiClassTracker", "ClassTable", "bp_step",
]
