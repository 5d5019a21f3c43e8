"""The version of the data the generator writes, in its own module so that the store can check what it
reads without importing the generator (which imports the store)."""

GENERATOR_VERSION = 3
"""2: surface points drawn in JAX (objects.surface), stratified; 3: too-deep poses drawn again."""
