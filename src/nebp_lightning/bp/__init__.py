"""Model-based BP multiobject tracking in pure torch (no Lightning, no file I/O)."""
