"""Training images, loaded once and kept in memory as uint8 (a quarter of float32); floats on demand."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from sadgs.errors import input_error
from sadgs.scene.types import Camera

GIB = 1024**3


def cache_bytes(cameras: list[Camera]) -> int:
    """Memory the cache of these cameras' images takes (uint8 RGB)."""
    return sum(c.width * c.height * 3 for c in cameras)


class ImageCache:
    """The images of `cameras` at their (training) resolution, decoded once."""

    def __init__(self, cameras: list[Camera], max_cache_gb: float, scene_root: Path | str, desc: str = "images"):
        needed = cache_bytes(cameras)
        if needed > max_cache_gb * GIB:
            factor = 2 ** math.ceil(math.log2(math.sqrt(needed / (max_cache_gb * GIB))))
            raise input_error(
                scene_root,
                f"caching {len(cameras)} images at {cameras[0].width}x{cameras[0].height} needs "
                f"{needed / GIB:.1f} GiB, more than --data.max-cache-gb {max_cache_gb:g}",
                f"lower the resolution, e.g. --data.downscale {factor}, or raise --data.max-cache-gb",
            )
        from sadgs.scene import load_image

        self.cameras = cameras
        self._images: list[torch.Tensor] = []
        for cam in tqdm(cameras, desc=f"loading {desc}", leave=False, disable=len(cameras) < 8):
            image = load_image(cam)
            if image.shape != (cam.height, cam.width, 3):
                raise input_error(cam.image_path, f"image is {image.shape}, expected {(cam.height, cam.width, 3)}")
            self._images.append(torch.from_numpy(np.round(np.clip(image, 0, 1) * 255).astype(np.uint8)))

    def __len__(self) -> int:
        return len(self._images)

    def __getitem__(self, index: int) -> torch.Tensor:
        """(H, W, 3) float32 in [0, 1]."""
        return self._images[index].to(torch.float32) / 255.0
