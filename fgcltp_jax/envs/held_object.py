"""What the hand holds, and the compliant mount that stands in for the grasp.

The fingers do not grip the object through simulated frictional contacts (MJX's soft contacts let a
squeezed object creep and jitter at 30 Hz control). Instead the object hangs from the hand on three
compliant joints in the plane of the pads: a slide along the object's axis (``u``, hand z), a slide
across it (``v``, hand x) and a hinge about the grasp axis (``phi``, hand y, the pads' normal). Their
stiffness plays the gel's tangential stiffness; their spring rest pose is the randomised in-hand offset
``(s, l, theta)``. External loads (the rack, the board, the object's weight) deflect the object from
that rest pose, and the deflection is exactly the rigid in-plane motion that the tactile sensor model
turns into marker fields and forces (``tactile_pads``). The gripper command sets the press depth of
both pads into the object.

Lengths in metres here (MuJoCo); the sensor works in millimetres.
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp


@dataclasses.dataclass(frozen=True)
class HeldObject:
    name: str
    kind: str  # "capsule" (tubes, pens) or "box" (an eraser); the pads press its +-y sides
    radius: float  # capsule radius, or the box's half thickness along the grasp axis (m)
    half_length: float  # half length of the capsule's cylinder / the box along the object axis (m)
    grasp_from_top: float  # from the grasp point up to the top end of the cylinder / box (m)
    mass: float  # kg
    half_width: float = 0.0  # box only: half extent across the axis, in the pad plane (m)
    rgba: str = "0.8 0.3 0.2 1"
    grip_depth: float = 0.45  # mm: both pads' press into the object at grip = 1
    # The mount plays the two pads in parallel, so its stiffness is twice one pad's tangential /
    # torsional stiffness as the sensor model gives it at ``grip_depth`` (measured with
    # ``sensor.sense`` on the dmtac profile; ``tests/test_envs_tactile.py`` checks the match).
    slide_stiffness: float = 18000.0  # N/m (a 16 mm capsule at 0.45 mm: ~9 N/mm a pad)
    hinge_stiffness: float = 0.8  # N m / rad (~0.4 N m / rad a pad)
    damping_ratio: float = 0.7
    slide_armature: float = 0.1  # kg: keeps the mount's natural frequency well below the physics rate
    hinge_armature: float = 1e-4  # kg m^2

    def __post_init__(self):
        if self.kind not in ("capsule", "box"):
            raise ValueError(f"held object kind must be 'capsule' or 'box', got {self.kind!r}")
        if min(self.radius, self.half_length, self.mass) <= 0:
            raise ValueError(f"held object {self.name!r}: radius, half_length and mass must be > 0")
        if self.kind == "box" and self.half_width <= 0:
            raise ValueError(f"box {self.name!r} needs half_width > 0")

    @property
    def geom_center_z(self) -> float:
        """Object-frame z of the geom's centre (the object frame sits at the grasp point)."""
        return self.grasp_from_top - self.half_length

    @property
    def tip_z(self) -> float:
        """Object-frame z of the lowest point (the tip) of the object."""
        return self.geom_center_z - self.half_length - (self.radius if self.kind == "capsule" else 0.0)

    def geom_xml(self) -> str:
        z = self.geom_center_z
        if self.kind == "capsule":
            return (
                f'<geom name="held" type="capsule" fromto="0 0 {z - self.half_length:.6f} 0 0 {z + self.half_length:.6f}" '
                f'size="{self.radius}" mass="{self.mass}" rgba="{self.rgba}" condim="3"/>'
            )
        return (
            f'<geom name="held" type="box" pos="0 0 {z:.6f}" size="{self.half_width} {self.radius} {self.half_length}" '
            f'mass="{self.mass}" rgba="{self.rgba}" condim="3"/>'
        )

    def mount_xml(self) -> str:
        # Damping from the damping ratio, with the object's mass (inertia about the grasp roughly
        # m L^2 / 3) plus the armature as the moving mass.
        slide_mass = self.mass + self.slide_armature
        inertia = self.mass * (2 * self.half_length) ** 2 / 3 + self.hinge_armature
        c_slide = 2 * self.damping_ratio * (self.slide_stiffness * slide_mass) ** 0.5
        c_hinge = 2 * self.damping_ratio * (self.hinge_stiffness * inertia) ** 0.5
        slide = f'stiffness="{self.slide_stiffness}" damping="{c_slide:.5g}" armature="{self.slide_armature}"'
        hinge = f'stiffness="{self.hinge_stiffness}" damping="{c_hinge:.5g}" armature="{self.hinge_armature}"'
        return (
            f'<joint name="mount_u" type="slide" axis="0 0 1" {slide}/>'
            f'<joint name="mount_v" type="slide" axis="1 0 0" {slide}/>'
            f'<joint name="mount_phi" type="hinge" axis="0 1 0" {hinge}/>'
        )

def point_in_hand(offset, z_local: float):
    """Hand-frame position (3,) of the object-axis point at object-frame height ``z_local`` when the
    object sits at mount pose ``offset`` = (s along hand z, l along hand x, theta about hand y)."""
    s, l, theta = offset[0], offset[1], offset[2]
    return jnp.stack([l + z_local * jnp.sin(theta), jnp.zeros_like(s), s + z_local * jnp.cos(theta)])
