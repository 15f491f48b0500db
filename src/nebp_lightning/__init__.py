"""nebp-lightning: neural-enhanced belief propagation (NEBP / NEBP+) multiobject tracking."""

__version__ = "0.1.0"
