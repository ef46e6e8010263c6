"""Embedded demo scenes: analytic primitives ray-cast exactly, with ground truth and realistic prior noise.

`generate_scene(load_spec(path), seed, out)` writes a scene (see `generate.py` for the layout);
`sadgs synth --spec FILE --seed N --out DIR` is the command line. The default spec is `tabletop.yaml`.
"""

from sadgs.synthetic.generate import generate_scene
from sadgs.synthetic.spec import DEFAULT_SPEC, SceneSpec, load_spec

__all__ = ["generate_scene", "load_spec", "SceneSpec", "DEFAULT_SPEC"]
