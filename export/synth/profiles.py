"""Scene variety (cameras, lighting, materials, textures) and the named dataset profiles.

A :class:`Variety` holds the ranges that scenes and frames are drawn from; a profile bundles a
variety with a resolution, sample counts, instance counts and a random-stream family
(``universe``), so that two profiles rendered with the same seed share no shape, scene or texture.

- ``legacy``: the original 320 x 240 set (ClearPose K for every frame, no crop-window rendering).
- ``accuracy``: the training distribution at the users' 640 x 480, several base cameras with
  focal and principal-point jitter, randomised lights, tables and glass, 60 shapes per category.
- ``novel``: a second test set unlike ``accuracy``: 848 x 480 with other cameras, studio lighting
  with spot lights, texture families and table finishes that ``accuracy`` never uses, other
  camera distances, and shapes drawn from its own streams (disjoint instances).
"""

from __future__ import annotations

from dataclasses import dataclass

from export.synth.textures import FAMILIES, TRAIN_FAMILIES
from transnet_infer.errors import InputError

TEXTURE_FAMILIES_TRAIN = TRAIN_FAMILIES
TEXTURE_FAMILIES_HELD_OUT = tuple(f for f in FAMILIES if f not in TRAIN_FAMILIES)
TABLE_MATERIALS = ("diffuse", "roughplastic", "plastic")
SKIES = ("windows", "studio")
LIGHT_KINDS = ("area", "spot")


@dataclass(frozen=True)
class BaseCamera:
    """A pinhole camera at its native resolution (fx = fy = f, docs/SPEC.md §1.1 pixel-centre convention)."""

    name: str
    width: int
    height: int
    f: float
    cx: float
    cy: float


#: ClearPose's camera (from the dataset's metadata).
CLEARPOSE = BaseCamera("clearpose", 640, 480, 601.3, 334.7, 248.0)


@dataclass(frozen=True)
class Variety:
    """Ranges that a profile draws scenes and frames from; (lo, hi) pairs are uniform ranges."""

    cameras: tuple[BaseCamera, ...] = (CLEARPOSE,)
    focal_jitter: float = 0.0  # relative: f' = f (1 + U(-j, j))
    principal_jitter: float = 0.0  # pixels at the output resolution, per axis: c' = c + U(-j, j)
    distance: tuple[float, float] = (0.4, 1.2)  # camera to look-at point (m)
    elevation: tuple[float, float] = (20.0, 70.0)  # degrees above the table
    texture_families: tuple[str, ...] = TEXTURE_FAMILIES_TRAIN
    table_materials: tuple[str, ...] = ("diffuse",)
    table_roughness: tuple[float, float] = (0.05, 0.3)  # GGX alpha of roughplastic tables
    sky: str = "windows"
    env_scale: tuple[float, float] = (0.3, 1.2)
    env_rotation: bool = False  # random azimuth of the environment map
    light_kind: str = "area"
    lights: tuple[int, int] = (0, 1)  # inclusive range of the number of lights
    light_radiance: tuple[float, float] = (0.8, 2.5)  # area: radiance; spot: intensity / 10
    light_warmth: tuple[float, float] = (0.0, 0.0)  # -1 cool (bluish) ... 1 warm (orange)
    light_height: tuple[float, float] = (1.5, 2.5)
    glass_rough_p: float = 0.15
    glass_roughness: tuple[float, float] = (0.005, 0.04)
    glass_tint_p: float = 0.25
    glass_tint_max: float = 0.12  # largest absorption per channel of a tinted glass

    def validate(self) -> None:
        """Raise InputError naming the first unusable field."""
        if not self.cameras:
            raise InputError("variety.cameras", "need at least one base camera")
        for fam in self.texture_families:
            if fam not in FAMILIES:
                raise InputError("variety.texture_families", f"unknown family {fam!r}")
        for mat in self.table_materials:
            if mat not in TABLE_MATERIALS:
                raise InputError("variety.table_materials", f"unknown material {mat!r}")
        if self.sky not in SKIES:
            raise InputError("variety.sky", f"must be one of {SKIES}, got {self.sky!r}")
        if self.light_kind not in LIGHT_KINDS:
            raise InputError("variety.light_kind", f"must be one of {LIGHT_KINDS}, got {self.light_kind!r}")
        if not 0 <= self.focal_jitter < 0.5 or self.principal_jitter < 0:
            raise InputError("variety", f"jitter out of range: {self.focal_jitter}, {self.principal_jitter}")
        if not 0 < self.distance[0] <= self.distance[1]:
            raise InputError("variety.distance", f"need 0 < near <= far, got {self.distance}")
        if not 0 <= self.lights[0] <= self.lights[1]:
            raise InputError("variety.lights", f"need 0 <= min <= max, got {self.lights}")


#: The original scene variety (one camera, sky with windows, matte tables).
LEGACY_VARIETY = Variety()


@dataclass(frozen=True)
class Profile:
    """Defaults of a dataset kind; the CLI overrides any of them."""

    width: int
    height: int
    spp: int
    background: tuple[int, int] | None  # (downscale, spp) of the cheap full frame; None = one render
    train_instances: int
    test_instances: int
    universe: int
    variety: Variety = LEGACY_VARIETY


# Nominal cameras: a RealSense-like colour camera (centred principal point) and a slightly wider
# and narrower lens, all at 640 x 480; stated as nominal, not as any unit's calibration.
_TRAIN_CAMERAS = (
    CLEARPOSE,
    BaseCamera("realsense_nominal", 640, 480, 615.0, 320.0, 240.0),
    BaseCamera("wide_nominal", 640, 480, 540.0, 322.0, 236.0),
    BaseCamera("narrow_nominal", 640, 480, 680.0, 316.0, 244.0),
)
# Held-out cameras at 848 x 480 (16:9): a RealSense-like 848-wide mode and a wide-angle lens.
_NOVEL_CAMERAS = (
    BaseCamera("realsense848_nominal", 848, 480, 610.0, 424.0, 240.0),
    BaseCamera("wide848_nominal", 848, 480, 455.0, 418.0, 246.0),
)

PROFILES: dict[str, Profile] = {
    "legacy": Profile(320, 240, 24, None, 20, 5, 0),
    "accuracy": Profile(
        640, 480, 36, (2, 8), 60, 10, 101,
        Variety(cameras=_TRAIN_CAMERAS, focal_jitter=0.05, principal_jitter=8.0, distance=(0.4, 1.2),
                table_materials=("diffuse", "roughplastic"), env_scale=(0.25, 1.5), env_rotation=True,
                light_kind="area", lights=(0, 2), light_radiance=(0.6, 3.0), light_warmth=(-0.6, 0.6),
                glass_rough_p=0.3, glass_roughness=(0.005, 0.08), glass_tint_p=0.4, glass_tint_max=0.2)),
    "novel": Profile(
        848, 480, 36, (2, 8), 1, 12, 102,
        Variety(cameras=_NOVEL_CAMERAS, focal_jitter=0.03, principal_jitter=6.0, distance=(0.5, 1.4),
                elevation=(25.0, 60.0), texture_families=TEXTURE_FAMILIES_HELD_OUT,
                table_materials=("plastic",), sky="studio", env_scale=(0.4, 1.0), env_rotation=True,
                light_kind="spot", lights=(1, 2), light_radiance=(1.0, 3.0), light_warmth=(-1.0, 1.0),
                light_height=(1.0, 1.8), glass_rough_p=0.3, glass_roughness=(0.01, 0.1), glass_tint_p=0.4,
                glass_tint_max=0.25)),
}

