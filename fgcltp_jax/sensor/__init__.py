"""The simulated vision-based tactile sensor (Contact3D-Sim's physical core)."""

from fgcltp_jax.sensor.heightfield import NO_SURFACE
from fgcltp_jax.sensor.model import Reading, check_inputs, sense, simulate
from fgcltp_jax.sensor.motion import Motion, press, press_slide, press_twist
from fgcltp_jax.sensor.profiles import PROFILES, SensorProfile, get_profile

__all__ = [
    "NO_SURFACE", "PROFILES", "Motion", "Reading", "SensorProfile", "check_inputs", "get_profile",
    "press", "press_slide", "press_twist", "sense", "simulate",
]
