"""Test configuration: CPU-only JAX, float32 by default, small compiles."""
import os

os.environ.setdefault("JAX_PLATFORMS", "cpu")
