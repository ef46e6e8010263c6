"""The scene spec: one YAML file with the objects, the camera orbit, the image size and every noise rate.

The spec is data, not a hyperparameter set: other scenes come from other specs. It is read into the
dataclasses below; every unknown key, missing value or wrong type is a one-line error naming the key.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

from sadgs.errors import input_error
from sadgs.io import read_yaml
from sadgs.synthetic.tracker_spec import FAILURE_MODES, TrackerSpec, failure_section
from sadgs.typed import build

DEFAULT_SPEC = Path(__file__).with_name("tabletop.yaml")

SHAPES = {
    "sphere": ("radius",),
    "ellipsoid": ("radii",),
    "box": ("size",),
    "cylinder": ("radius", "height"),
    "cone": ("r_bottom", "r_top", "height"),
    "torus": ("major", "minor"),
    "bowl": ("radius", "thickness"),
}
"""Primitive shape → its required size fields (all in the part's local frame, metres)."""

TEXTURES = ("solid", "wood", "stripes", "noise", "faces", "cube")


@dataclass
class TextureSpec:
    """A procedural texture, evaluated at the surface point in the part's local frame."""

    kind: str = "solid"
    """solid | wood (stripes with wobble along local x) | stripes (two colours along `axis`) | noise
    (value noise modulating `color`) | faces (`color` on the sides, `top`/`bottom` on caps) | cube
    (a 3×3 sticker cube: one of `colors` per face, dark lines between the stickers)."""
    color: tuple[float, float, float] = (0.8, 0.8, 0.8)
    color2: tuple[float, float, float] = (0.5, 0.5, 0.5)
    """Second colour of `wood` and `stripes`."""
    top: Optional[tuple[float, float, float]] = None
    bottom: Optional[tuple[float, float, float]] = None
    colors: tuple[tuple[float, float, float], ...] = ()
    """Six face colours of `cube`, in the order +x, -x, +y, -y, +z, -z."""
    period: float = 0.04
    """Stripe period (metres) of `wood` and `stripes`; feature size of `noise`."""
    axis: int = 2
    """Local axis (0, 1, 2) along which `stripes` alternate."""
    amount: float = 0.15
    """Relative brightness variation of `noise` and `wood`."""


@dataclass
class PartSpec:
    """One analytic primitive of an object, placed by `center` and `rotate` (degrees, applied x then y then z)."""

    shape: str
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotate: tuple[float, float, float] = (0.0, 0.0, 0.0)
    radius: Optional[float] = None
    radii: Optional[tuple[float, float, float]] = None
    size: Optional[tuple[float, float, float]] = None
    """Full edge lengths of a box."""
    height: Optional[float] = None
    """Cylinders and cones rise from z = 0 to z = height in the local frame."""
    r_bottom: Optional[float] = None
    r_top: Optional[float] = None
    major: Optional[float] = None
    minor: Optional[float] = None
    thickness: Optional[float] = None
    """Wall thickness of a bowl: a spherical shell of outer `radius` below its rim plane z = 0."""
    texture: TextureSpec = field(default_factory=TextureSpec)


@dataclass
class ObjectSpec:
    name: str
    """Identifier used in the spec (id switches, re-entry) and in tracks.json."""
    query: str
    """The open-vocabulary query text: the category in the LERF labels."""
    parts: tuple[PartSpec, ...]
    phrases: tuple[str, ...]
    """What a VLM would call it from different views: synonyms, attribute variants, partial views."""
    wrong_attribute: tuple[str, ...] = ()
    """Descriptions with one attribute wrong (outliers), e.g. "a blue mug" for the red mug."""


@dataclass
class ImageSpec:
    width: int = 160
    height: int = 120
    fov_x_deg: float = 55.0
    supersample: int = 3
    """RGB is the mean of supersample × supersample rays per pixel; ids and depth use the pixel centre."""


@dataclass
class OrbitSpec:
    """Cameras on a hemisphere around `look_at`, in trajectory order."""

    views: int = 60
    radius: float = 0.9
    look_at: tuple[float, float, float] = (0.0, 0.0, 0.04)
    elevation_deg: tuple[float, float] = (32.0, 62.0)
    """The elevation swings between these two values, `elevation_cycles` times per trajectory."""
    elevation_cycles: float = 2.0
    azimuth_start_deg: float = 0.0
    turns: float = 1.0
    """Azimuth sweep in full turns over the trajectory (views are spaced evenly, the last one before 360°)."""


@dataclass
class LightSpec:
    direction: tuple[float, float, float] = (0.4, -0.3, 1.0)
    """Direction towards the light (world, z up)."""
    ambient: float = 0.35
    diffuse: float = 0.75
    sky_top: tuple[float, float, float] = (0.62, 0.74, 0.9)
    sky_bottom: tuple[float, float, float] = (0.88, 0.9, 0.93)


@dataclass
class TableSpec:
    """The table: a box whose top face is z = 0. Its pixels are background (id 0), as trackers give."""

    size: tuple[float, float, float] = (3.0, 3.0, 0.05)
    texture: TextureSpec = field(default_factory=lambda: TextureSpec(kind="wood"))


@dataclass
class SparseSpec:
    points: int = 4000
    """Surface points sampled at random pixel centres of random views, before dropping short tracks."""
    min_track: int = 2
    """Keep a point only when this many images see it (SfM triangulates from two or more)."""


@dataclass
class LabelSpec:
    min_area_px: int = 16
    """An object enters a frame's LERF label only with at least this many visible pixels."""
    scale: int = 1
    """Labels are written at `scale`× the image resolution (each object's mask upscaled nearest-neighbour,
    then traced). The LERF-OVS protocol filters with fixed 30×30 and 7×7 pixel
    windows, sized for its ~1000×730 frames; at 160×120 a 30-px window spans a quarter of the image, so
    the default spec writes its labels at 4× (640×480) and `sadgs eval` renders at the label size."""


def only_failures(spec: SceneSpec, names: tuple[str, ...]) -> SceneSpec:
    """`spec` with exactly the named tracker failure modes on (at the spec's rates) and every other one off."""
    unknown = [n for n in names if n not in FAILURE_MODES]
    if unknown:
        raise ValueError(f"unknown failure mode {unknown[0]!r} (use {', '.join(FAILURE_MODES)})")
    tracker = spec.tracker
    changes = {failure_section(n): dataclasses.replace(getattr(tracker, failure_section(n)), enabled=n in names)
               for n in FAILURE_MODES}
    return dataclasses.replace(spec, tracker=dataclasses.replace(tracker, **changes))


@dataclass
class DescriptionSpec:
    views_per_track: int = 8
    outlier_rate: float = 0.20
    """Fraction of all descriptions (exactly round(rate · n), chosen at random) replaced by an outlier."""
    outlier_kinds: tuple[str, ...] = ("neighbour", "background", "wrong_attribute")
    background_words: tuple[str, ...] = ("table", "wooden table", "background", "tablecloth")


@dataclass
class SceneSpec:
    scene: str
    """Scene name: the folder under `label/`."""
    objects: tuple[ObjectSpec, ...]
    image: ImageSpec = field(default_factory=ImageSpec)
    orbit: OrbitSpec = field(default_factory=OrbitSpec)
    light: LightSpec = field(default_factory=LightSpec)
    table: TableSpec = field(default_factory=TableSpec)
    sparse: SparseSpec = field(default_factory=SparseSpec)
    labels: LabelSpec = field(default_factory=LabelSpec)
    tracker: TrackerSpec = field(default_factory=TrackerSpec)
    descriptions: DescriptionSpec = field(default_factory=DescriptionSpec)


OUTLIER_KINDS = ("neighbour", "background", "wrong_attribute")


def _validate(spec: SceneSpec) -> None:
    """Checks that the types alone do not express; raises ValueError naming the key."""
    if not re.fullmatch(r"[A-Za-z0-9_.-]+", spec.scene) or spec.scene.startswith("."):
        raise ValueError(f"scene: {spec.scene!r} must be a plain folder name (letters, digits, _ . -)")
    if not 8 <= len(spec.objects) <= 254:
        raise ValueError(f"objects: expected 8 to 254 objects, got {len(spec.objects)}")
    names = [o.name for o in spec.objects]
    for i, obj in enumerate(spec.objects):
        if names.index(obj.name) != i:
            raise ValueError(f"objects[{i}].name: {obj.name!r} is used twice")
        if not obj.parts:
            raise ValueError(f"objects[{i}].parts: an object needs at least one part")
        if not obj.phrases:
            raise ValueError(f"objects[{i}].phrases: an object needs at least one phrase")
        for j, part in enumerate(obj.parts):
            where = f"objects[{i}].parts[{j}]"
            if part.shape not in SHAPES:
                raise ValueError(f"{where}.shape: unknown {part.shape!r} (use one of {', '.join(SHAPES)})")
            for key in SHAPES[part.shape]:
                value = getattr(part, key)
                if value is None:
                    raise ValueError(f"{where}.{key}: required for a {part.shape}")
                smallest = min(value) if isinstance(value, tuple) else value
                if smallest < 0 or (smallest == 0 and key not in ("r_bottom", "r_top")):
                    raise ValueError(f"{where}.{key}: must be positive")
            if part.shape == "cone" and part.r_bottom == part.r_top == 0:
                raise ValueError(f"{where}: a cone needs r_bottom > 0 or r_top > 0")
            if part.shape == "bowl" and part.thickness >= part.radius:
                raise ValueError(f"{where}.thickness: must be smaller than the radius")
            if part.shape == "torus" and part.minor >= part.major:
                raise ValueError(f"{where}.minor: must be smaller than major")
            _validate_texture(part.texture, f"{where}.texture")
    _validate_texture(spec.table.texture, "table.texture")
    img = spec.image
    if img.width < 8 or img.height < 8 or not 1 <= img.supersample <= 8 or not 1.0 < img.fov_x_deg < 170.0:
        raise ValueError("image: need width, height >= 8, supersample in 1..8 and fov_x_deg in (1, 170)")
    if spec.orbit.views < 2 or spec.orbit.radius <= 0:
        raise ValueError("orbit: need views >= 2 and radius > 0")
    lo, hi = spec.orbit.elevation_deg
    if not 0.0 < lo <= hi < 90.0:
        raise ValueError("orbit.elevation_deg: need 0 < low <= high < 90")
    tracker = spec.tracker
    for key, rate in [
        ("tracker.leakage.frame_fraction", tracker.leakage.frame_fraction),
        ("tracker.id_switch.run_fraction", tracker.id_switch.run_fraction),
        ("tracker.missed.rate", tracker.missed.rate),
        ("tracker.split.frame_fraction", tracker.split.frame_fraction),
        ("tracker.merge.frame_fraction", tracker.merge.frame_fraction),
        ("tracker.inconsistency.frame_fraction", tracker.inconsistency.frame_fraction),
        ("tracker.bleeding.frame_fraction", tracker.bleeding.frame_fraction),
        ("descriptions.outlier_rate", spec.descriptions.outlier_rate),
    ]:
        if not 0.0 <= rate <= 1.0:
            raise ValueError(f"{key}: {rate} is not in [0, 1]")
    if tracker.spurious.blobs_per_frame < 0:
        raise ValueError("tracker.spurious.blobs_per_frame: must be >= 0")
    for key, (a, b) in [("tracker.leakage.grow_px", tracker.leakage.grow_px), ("tracker.spurious.radius_px", tracker.spurious.radius_px),
                        ("tracker.bleeding.band_px", tracker.bleeding.band_px)]:
        if not 1 <= a <= b:
            raise ValueError(f"{key}: need 1 <= low <= high, got [{a}, {b}]")
    for key, (a, b) in [("tracker.split.part_fraction", tracker.split.part_fraction),
                        ("tracker.inconsistency.part_fraction", tracker.inconsistency.part_fraction)]:
        if not 0.0 < a <= b < 1.0:
            raise ValueError(f"{key}: need 0 < low <= high < 1, got [{a}, {b}]")
    if tracker.bleeding.min_depth_step < 0:
        raise ValueError("tracker.bleeding.min_depth_step: must be >= 0")
    for k, (a, b) in enumerate(tracker.id_switch.pairs):
        for name in (a, b):
            if name not in names:
                raise ValueError(f"tracker.id_switch.pairs[{k}]: no object named {name!r}")
        if a == b:
            raise ValueError(f"tracker.id_switch.pairs[{k}]: an object cannot swap with itself")
    if tracker.reentry.object != "auto" and tracker.reentry.object not in names:
        raise ValueError(f"tracker.reentry.object: no object named {tracker.reentry.object!r} (or use auto)")
    for kind in spec.descriptions.outlier_kinds:
        if kind not in OUTLIER_KINDS:
            raise ValueError(f"descriptions.outlier_kinds: unknown {kind!r} (use {', '.join(OUTLIER_KINDS)})")
    if spec.descriptions.views_per_track < 1:
        raise ValueError("descriptions.views_per_track: must be >= 1")
    if spec.labels.scale < 1:
        raise ValueError("labels.scale: must be >= 1")


def _validate_texture(tex: TextureSpec, where: str) -> None:
    if tex.kind not in TEXTURES:
        raise ValueError(f"{where}.kind: unknown {tex.kind!r} (use one of {', '.join(TEXTURES)})")
    if tex.kind == "cube" and len(tex.colors) != 6:
        raise ValueError(f"{where}.colors: a cube texture needs 6 face colours")
    if tex.axis not in (0, 1, 2):
        raise ValueError(f"{where}.axis: must be 0, 1 or 2")
    if tex.period <= 0:
        raise ValueError(f"{where}.period: must be > 0")


def spec_from_dict(data: Any) -> SceneSpec:
    """Build and validate a spec from parsed YAML; raises ValueError naming the offending key."""
    if not isinstance(data, dict):
        raise ValueError("the spec must be a mapping at the top level")
    spec = build(SceneSpec, data)
    _validate(spec)
    return spec


def load_spec(path: Path | str | None = None) -> SceneSpec:
    """Read a scene spec (YAML); `None` reads the default tabletop spec shipped with sadgs."""
    path = Path(path) if path is not None else DEFAULT_SPEC
    data = read_yaml(path, "spec file", "pass an existing YAML file to --spec, or omit --spec for the default")
    try:
        return spec_from_dict(data)
    except ValueError as exc:
        raise input_error(path, str(exc), "fix the spec file") from None


def spec_to_dict(spec: SceneSpec) -> dict:
    """The spec as plain data, recorded next to the generated scene."""
    return dataclasses.asdict(spec)


__all__ = ["SceneSpec", "ObjectSpec", "PartSpec", "TextureSpec", "load_spec", "spec_from_dict", "spec_to_dict", "DEFAULT_SPEC",
           "only_failures"]
