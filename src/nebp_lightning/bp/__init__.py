"""Model-based BP multiobject tracking in pure torch (no Lightning, no file I/O)."""

from nebp_lightning.bp.association import association_marginals
from nebp_lightning.bp.params import ClassParams, load_class_params

__all__ = ["association_marginals", "ClassParams", "load_class_params"]
