"""Physically based synthetic transparent-object RGB-D data in the ClearPose layout (docs/SPEC.md §3.2).

Mitsuba 3 renders the colour (dielectric glass: refraction, Fresnel, total internal reflection);
ground truth is ray-cast at pixel centres; raw depth comes from a sensor model of ToF /
structured light on glass. ``python -m export.synth --help`` runs it; docs/SYNTH.md documents it.
"""

from export.synth.generate import SynthConfig, generate_dataset, scaled_intrinsics

__all__ = ["SynthConfig", "generate_dataset", "scaled_intrinsics"]
