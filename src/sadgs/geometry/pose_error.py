"""How far recovered cameras are from reference ones, once the similarity that structure from motion cannot
know (the world's scale, rotation and origin) is taken out: Umeyama's least-squares similarity between the
camera centres, then per camera the angle between the orientations and the distance between the centres."""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from sadgs.errors import SadgsError
from sadgs.scene.types import Camera


def similarity(source: np.ndarray, target: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """(s, R, t) minimising Σ |target − (s R source + t)|² over points (N, 3), N ≥ 3 (Umeyama 1991)."""
    mu_s, mu_t = source.mean(axis=0), target.mean(axis=0)
    a, b = source - mu_s, target - mu_t
    U, singular, Vt = np.linalg.svd(b.T @ a / len(source))
    d = np.ones(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        d[2] = -1.0
    R = U @ np.diag(d) @ Vt
    variance = float((a**2).sum() / len(source))
    s = float((singular * d).sum() / variance) if variance > 0 else 1.0
    return s, R, mu_t - s * R @ mu_s


def rotation_angle_deg(R: np.ndarray) -> float:
    """The angle of a rotation matrix in degrees."""
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))))


def pose_errors(recovered: Sequence[Camera], reference: Sequence[Camera], extent: float) -> dict[str, Any]:
    """The cameras of `recovered` (matched to `reference` by name) aligned onto the reference's by a similarity
    of their centres: rotation errors in degrees, position errors as a fraction of `extent` (the reference
    scene's), median and largest, and the median parts along and across the reference camera's line of sight
    (a focal length traded for depth moves a camera along it)."""
    by_name = {c.name: c for c in reference}
    pairs = [(c, by_name[c.name]) for c in recovered if c.name in by_name]
    if len(pairs) < 3:
        raise SadgsError(f"{len(pairs)} cameras in common by name: a similarity needs 3")
    ours = np.stack([c.center for c, _ in pairs])
    theirs = np.stack([c.center for _, c in pairs])
    s, R, t = similarity(ours, theirs)
    rotation = [rotation_angle_deg(ref.world_to_camera[:3, :3] @ R @ rec.world_to_camera[:3, :3].T) for rec, ref in pairs]
    offsets = (ours @ (s * R).T + t - theirs) / extent
    sight = np.stack([ref.world_to_camera[2, :3] for _, ref in pairs])  # the optical axis in the world
    along = np.abs(np.sum(offsets * sight, axis=1))
    position = np.linalg.norm(offsets, axis=1)
    across = np.sqrt(np.maximum(position**2 - along**2, 0.0))
    return {"cameras": len(pairs), "median_rotation_deg": float(np.median(rotation)), "max_rotation_deg": float(np.max(rotation)),
            "median_position": float(np.median(position)), "max_position": float(np.max(position)),
            "median_position_along_sight": float(np.median(along)), "median_position_across_sight": float(np.median(across)),
            "scale": s}
