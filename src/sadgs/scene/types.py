"""The one scene type every loader returns and every stage reads."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional, Tuple

import numpy as np

Split = Literal["train", "test"]


@dataclass
class Camera:
    """A pinhole camera: OpenCV axes (x right, y down, z forward), pixel centres at +0.5."""

    name: str
    """Image file name (with extension), unique within the scene; cameras are sorted by it."""
    K: np.ndarray
    """3×3 intrinsics at `width`×`height`, float64."""
    world_to_camera: np.ndarray
    """4×4 world-to-camera transform, float64."""
    width: int
    height: int
    image_path: Path
    split: Split = "train"
    distortion: Optional[np.ndarray] = None
    """OpenCV (k1, k2, p1, p2, k3) of the file on disk, or None. `K` and the size are those of the
    undistorted pinhole image that `load_image` returns (it removes the distortion)."""
    depth_range: Optional[Tuple[float, float]] = None
    """(near, far) scene depth from LLFF `poses_bounds.npy`, when the format has it."""
    source_model: str = "PINHOLE"
    """Camera model of the source (COLMAP model name; LLFF is PINHOLE; transforms.json is OPENCV when it
    has distortion), reported by `sadgs inspect`."""

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates."""
        R = self.world_to_camera[:3, :3]
        t = self.world_to_camera[:3, 3]
        return -R.T @ t


@dataclass
class Scene:
    """Cameras sorted by image name, optional sparse points with colours, and the scene's size."""

    root: Path
    format: str
    """`colmap`, `llff` or `transforms` (nerfstudio / instant-ngp)."""
    cameras: list[Camera]
    points: Optional[np.ndarray] = None
    """N×3 float32 sparse points (world), or None."""
    point_colors: Optional[np.ndarray] = None
    """N×3 uint8 colours of the sparse points, or None."""
    center: np.ndarray = field(default_factory=lambda: np.zeros(3))
    extent: float = 1.0
    """Radius of the sphere around `center` that holds the camera centres (×1.1, as 3DGS)."""

    def split(self, which: Split) -> list[Camera]:
        return [c for c in self.cameras if c.split == which]

    @property
    def train_cameras(self) -> list[Camera]:
        return self.split("train")

    @property
    def test_cameras(self) -> list[Camera]:
        return self.split("test")
