"""Class vocabularies shared by the object library, the labels and the language (one place).

Shape classes name the object's shape as a tactile sensor sees it; texture classes name the surface
finish embossed on its geometry. ``irregular`` / ``unknown`` are for meshes loaded without tags.
"""

SHAPE_CLASSES: tuple[str, ...] = (
    "sphere", "cylinder", "capsule", "box", "cone", "torus", "ellipsoid",
    "cross", "star", "hexagon", "triangle", "square", "u_cylinder", "groove", "ring",
    "nut", "bolt", "washer", "gear", "peg", "pin", "key", "bearing",
    "household", "irregular",
)

TEXTURE_CLASSES: tuple[str, ...] = ("smooth", "ribbed", "grooved", "knurled", "dotted", "threaded", "rough", "unknown")

CATEGORIES: tuple[str, ...] = ("primitive", "indenter", "industrial", "household", "loaded")


def class_index(vocabulary: tuple[str, ...], name: str) -> int:
    try:
        return vocabulary.index(name)
    except ValueError:
        raise ValueError(f"unknown class {name!r}; known: {', '.join(vocabulary)}") from None
