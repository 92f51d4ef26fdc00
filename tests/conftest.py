"""Test-wide settings. Environment variables must be set before JAX is imported."""

import os

# MuJoCo MJX on the CPU with current jaxlib: without this one step can take seconds.
_flag = "--xla_cpu_use_fusion_emitters=false"
if _flag not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + _flag).strip()
os.environ.setdefault("JAX_PLATFORMS", "cpu")
