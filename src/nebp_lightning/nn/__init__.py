"""The NEBP+ neural architecture (paper Sec. III-B to III-D)."""
