"""The version of the data the generator writes, in its own module so that the store can check what it
reads without importing the generator (which imports the store)."""

GENERATOR_VERSION = 4
"""2: surface points drawn in JAX (objects.surface), stratified; 3: too-deep poses drawn again;
4: ``shape`` is the deformation shape of the contact patch (``labels.SHAPE_CLASSES``, with
``shape_valid``), the object's class moved to ``object_class``; the real-proxy's calibration is drawn once
per sensor unit (``proxy_units``), every frame records its ``sensor_unit`` and the metadata each unit's
calibration and own rest frame (``sensor_units``), against which the loader measures displacement."""
