import os

# Tests run on the CPU and must not grab a GPU's memory if one is present.
os.environ.setdefault("JAX_PLATFORMS", "cpu")
