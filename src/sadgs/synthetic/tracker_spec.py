"""The scene spec's `tracker` section: one dataclass per SAM + DEVA failure mode, with its switch and rates.

`TrackerSpec` holds a section per failure mode (read by `tracker_noise.py`), and `FAILURE_MODES` names them
as `sadgs bench --failures` takes them. They are their own file because this is the part of the spec that
grows with every new failure mode, and it needs nothing of the scene: `spec.py` imports it into `SceneSpec`
and keeps what needs the whole spec (`_validate`, which also checks these sections, and `only_failures`).
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class LeakageSpec:
    enabled: bool = True
    frame_fraction: float = 0.30
    """Fraction of the frames (exactly round(fraction · views), chosen at random) with leakage."""
    grow_px: tuple[int, int] = (2, 5)
    """Each mask grows by a random integer number of pixels in this range into its neighbours' pixels."""


@dataclass
class IdSwitchSpec:
    enabled: bool = True
    pairs: tuple[tuple[str, str], ...] = ()
    """Pairs of adjacent objects (by name) whose track ids swap over one contiguous run each."""
    run_fraction: float = 0.15


@dataclass
class ReentrySpec:
    enabled: bool = True
    object: str = "auto"
    """Object (by name) that gets a new track id when it becomes visible again after leaving the view
    (no visible pixel: out of frame or fully occluded); `auto` picks the first object that leaves and returns."""


@dataclass
class MissedSpec:
    enabled: bool = True
    rate: float = 0.05
    """Fraction of the visible (frame, track) instances dropped to background (exactly round(rate · n))."""


@dataclass
class SpuriousSpec:
    enabled: bool = True
    blobs_per_frame: float = 0.5
    """Mean of the Poisson number of blobs per frame."""
    radius_px: tuple[int, int] = (2, 4)


@dataclass
class SplitSpec:
    """Over-segmentation: one object cut in two ids, as SAM gives a part its own mask."""

    enabled: bool = False
    frame_fraction: float = 0.3
    """Fraction of the frames (exactly round(fraction · views), chosen at random) where one visible object,
    chosen at random, is cut by a straight line across a random direction; the far side gets the object's
    part track (one extra track per object that is ever split, described like the object)."""
    part_fraction: tuple[float, float] = (0.3, 0.5)
    """The cut-off side holds this share of the object's pixels (uniform in the range)."""


@dataclass
class MergeSpec:
    """Under-segmentation: two touching objects under one id."""

    enabled: bool = False
    frame_fraction: float = 0.3
    """Fraction of the frames in which two objects touch (exactly round(fraction · those frames)) where one
    touching pair, chosen at random, is merged: the second object's pixels take the first one's track."""


@dataclass
class InconsistencySpec:
    """Cross-view inconsistency: a part of an object takes another object's id in some views."""

    enabled: bool = False
    frame_fraction: float = 0.3
    """Fraction of the frames (exactly round(fraction · views), chosen at random) where one visible object,
    chosen at random, gives a part of itself (cut as in `split`) to the track of the nearest other visible
    object (smallest distance between their pixels)."""
    part_fraction: tuple[float, float] = (0.2, 0.5)
    """The share of the object's pixels that takes the other id (uniform in the range)."""


@dataclass
class BleedingSpec:
    """Boundary bleeding across depth edges: the front object's mask spills onto what lies behind it."""

    enabled: bool = False
    frame_fraction: float = 0.5
    """Fraction of the frames (exactly round(fraction · views), chosen at random) with bleeding."""
    band_px: tuple[int, int] = (2, 6)
    """In a bleeding frame each mask spills a random integer number of pixels in this range (per object and
    frame) onto the pixels around it that lie behind it: the object or table behind, or the sky."""
    min_depth_step: float = 0.02
    """A pixel lies behind the mask when its true depth exceeds the depth of the nearest mask pixel by at
    least this much (scene units): a depth edge, not the same surface."""


@dataclass
class TrackerSpec:
    """Failure modes of SAM + DEVA tracking, applied in this order: switches, split, merge, inconsistency,
    bleeding, leakage, misses, spurious."""

    min_instance_px: int = 1
    """A track takes part in a frame (and can be dropped) when it has at least this many pixels."""
    leakage: LeakageSpec = field(default_factory=LeakageSpec)
    id_switch: IdSwitchSpec = field(default_factory=IdSwitchSpec)
    reentry: ReentrySpec = field(default_factory=ReentrySpec)
    missed: MissedSpec = field(default_factory=MissedSpec)
    spurious: SpuriousSpec = field(default_factory=SpuriousSpec)
    split: SplitSpec = field(default_factory=SplitSpec)
    merge: MergeSpec = field(default_factory=MergeSpec)
    inconsistency: InconsistencySpec = field(default_factory=InconsistencySpec)
    bleeding: BleedingSpec = field(default_factory=BleedingSpec)


FAILURE_MODES = ("bleeding", "inconsistency", "merge", "split", "swap", "leakage", "missed", "spurious", "reentry")
"""Names of the tracker's failure modes (`swap` is `tracker.id_switch`), as `sadgs bench --failures` takes them."""


def failure_section(name: str) -> str:
    """The TrackerSpec field of a failure mode."""
    return "id_switch" if name == "swap" else name
