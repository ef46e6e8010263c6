"""`sadgs synth`: write a synthetic scene from a spec (imports numpy/scipy only when it runs)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional


@dataclass
class SynthCommand:
    """Generate a synthetic tabletop scene: images, COLMAP model, ground truth, noisy tracker masks and descriptions."""

    out: Path
    """Output folder (written atomically: a crashed run leaves no complete-looking scene)."""
    spec: Optional[Path] = None
    """Scene spec (YAML); default: the tabletop spec shipped with sadgs."""
    seed: int = 0
    """Seed of every random choice (sparse points, noise, descriptions); same spec + seed = identical files."""
    overwrite: bool = False
    """Replace an existing generated scene in `out`."""
    progress: bool = True
    """Show a progress bar while the views are ray-cast."""

    def run(self) -> int:
        from sadgs.synthetic.generate import generate_scene
        from sadgs.synthetic.spec import load_spec

        summary = generate_scene(load_spec(self.spec), self.seed, self.out, spec_path=self.spec, overwrite=self.overwrite, progress=self.progress)
        print(
            f"wrote {self.out}: {summary['views']} views, {summary['objects']} objects, {summary['tracks']} tracks, "
            f"{summary['sparse_points']} sparse points, {100 * summary['wrong_foreground_fraction']:.1f}% foreground pixels "
            f"with a wrong tracker id ({summary['seconds']:.1f} s)"
        )
        return 0
