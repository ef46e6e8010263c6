"""Whether the installed pycolmap can triangulate points from known poses (`sadgs.geometry.triangulate`).

It lives with the scene readers so that `sadgs inspect` can say what the geometry stage will do with a
capture without points, without importing the geometry stage.
"""

from __future__ import annotations

from typing import Any, Optional

TRIANGULATION_API = ("FeatureExtractor", "Database.open", "Reconstruction.add_camera_with_trivial_rig",
                     "Reconstruction.add_image_with_trivial_frame", "match_image_pairs", "triangulate_points")
"""The pycolmap names the triangulation uses (the rig/frame API of pycolmap 4.x; checked with 4.2.1)."""


def triangulation_unavailable() -> Optional[str]:
    """Why pycolmap cannot triangulate here (not importable, or an older API without one of the names), or None."""
    try:
        import pycolmap
    except ImportError as exc:
        return f"pycolmap is not importable ({exc})"
    for name in TRIANGULATION_API:
        target: Any = pycolmap
        for part in name.split("."):
            target = getattr(target, part, None)
        if target is None:
            return f"pycolmap {getattr(pycolmap, '__version__', '?')} has no {name} (pycolmap>=4.2 has)"
    return None
