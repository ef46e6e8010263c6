"""Typed configs for every stage, with the paper's defaults, and the presets `paper` and `demo`.

This module is the only place where the paper's hyperparameters are written down. Every field can be
overridden on the command line (tyro turns `GeometryConfig.iterations` into `--geometry.iterations`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Literal, Optional, Tuple

Backend = Literal["auto", "torch", "cpu", "gsplat"]
PresetName = Literal["paper", "demo"]


@dataclass
class DataConfig:
    """How a scene is read: format, resolution and the train/test split."""

    format: Literal["auto", "colmap", "llff", "transforms"] = "auto"
    """Scene format; `auto` picks COLMAP for `sparse/0`, LLFF for `poses_bounds.npy`, else `transforms.json`."""

    downscale: int = 1
    """Divide the image resolution by this factor (uses `images_N` when present, else resizes in memory)."""
    test_every: int = 8
    """Hold out every N-th image (sorted by name) for testing: the LLFF convention. 0 = no test views."""
    test_list: Optional[Tuple[str, ...]] = None
    """Explicit test image names; overrides `test_every`."""
    missing_images: Literal["error", "skip"] = "error"
    """An image listed by the poses but absent on disk: `error`, or `skip` the camera (instant-ngp's fox
    lists frames its repository no longer ships)."""
    max_cache_gb: float = 8.0
    """Refuse to cache more than this many GiB of training images in memory."""


@dataclass
class DensifyConfig:
    """3DGS adaptive density control (gsplat DefaultStrategy fields and defaults)."""

    prune_opa: float = 0.005
    grow_grad2d: float = 0.0002
    grow_scale3d: float = 0.01
    grow_scale2d: float = 0.05
    prune_scale3d: float = 0.1
    prune_scale2d: float = 0.15
    refine_start_iter: int = 500
    refine_stop_iter: int = 15_000
    refine_every: int = 100
    reset_every: int = 3000
    max_gaussians: int = 3_000_000
    """Stop growing beyond this many Gaussians (a memory guard; the paper sets no cap)."""


@dataclass
class GeometryConfig:
    """RGB 3DGS training (paper: 30k iterations with the 3DGS defaults)."""

    iterations: int = 30_000
    sh_degree: int = 3
    sh_degree_interval: int = 1000
    """Raise the active SH degree by one every this many iterations."""
    ssim_lambda: float = 0.2
    init_opacity: float = 0.1
    init_knn: int = 3
    init_random_points: int = 100_000
    """Points drawn inside the cameras' view bounds when the scene has no sparse points."""
    lr_means: float = 1.6e-4
    """Multiplied by the scene extent; decays exponentially to `lr_means_final` times the extent."""
    lr_means_final: float = 1.6e-6
    lr_sh0: float = 2.5e-3
    lr_shN: float = 2.5e-3 / 20
    lr_opacities: float = 0.05
    lr_scales: float = 5e-3
    lr_quats: float = 1e-3
    densify: DensifyConfig = field(default_factory=DensifyConfig)
    background: Tuple[float, float, float] = (0.0, 0.0, 0.0)
    random_background: bool = False
    eval_every: int = 0
    """Evaluate on the test views every N iterations (0 = only at the end)."""
    checkpoint_every: int = 5000
    backend: Backend = "auto"
    seed: int = 0


@dataclass
class TextEncoderConfig:
    """Text encoder: `minilm` (offline default), `openclip:<arch>/<pretrained or path>`, `hf-clip:<path>`."""

    name: str = "minilm"
    device: str = "cpu"
    batch_size: int = 64


@dataclass
class AnchorConfig:
    """Consensus anchors (paper §SAD)."""

    tau: float = 0.70
    """Keep a description when cos(z, mean) > tau. Measured for the default encoder (MiniLM) with
    `benchmarks/anchor_tau.py` (8 objects × 40 draws of 10 descriptions, 20% outliers): paraphrases sit at
    0.76-0.95 from their mean (5th-95th percentile), a neighbour's name at 0.32-0.59 and a background word
    at 0.31-0.50. At 0.70, 98% of paraphrases are kept and 99.7% of neighbours / 100% of background words
    dropped; 0.80 drops 13% of good paraphrases for no extra outlier rejection. The paper does not publish
    its value. CLIP text space is typically more compressed (unrelated phrases sit closer; not measured
    here, no CLIP weights offline): rerun the benchmark with `--encoder openclip:...` before using CLIP."""
    similarity_mark: float = 0.70
    """Anchor pairs above this cosine are marked in the ambiguity figure (the paper's 0.70)."""


@dataclass
class GSFLConfig:
    """Geo-Semantic Feedback Loop (paper §GSFL, Algorithm 1)."""

    enabled: bool = True
    depth_lambda: float = 0.1
    """λ in C = (1+cos)/2 · exp(-λ|∇D|)."""
    warmup_fraction: float = 0.25
    """GSFL starts after this fraction of the semantic iterations (paper: 5000 of 20000)."""
    ramp_fraction: float = 0.5
    """τ_conf ramps over this fraction of the semantic iterations (paper: 10000 of 20000)."""
    tau_conf_start: float = 0.50
    tau_conf_end: float = 0.65
    tau_acc: float = 0.60
    margin: float = 0.05
    anchor_every: int = 500
    """Anchor EMA period Δ_anc in iterations (paper: 500)."""
    anchor_momentum: float = 0.999
    gate1: bool = True
    gate2: bool = True
    gate3: bool = True
    anchor_ema: bool = True


@dataclass
class SemanticConfig:
    """Semantic field training with frozen geometry (paper: 20k iterations)."""

    iterations: int = 20_000
    feature_dim: int = 16
    hidden_dim: int = 128
    targets: Literal["anchor", "per-view"] = "anchor"
    """`anchor`: consensus anchors (SAD). `per-view`: each view's own description embedding (baseline)."""
    lr_features: float = 2.5e-3
    lr_head: float = 1e-3
    init_feature_std: float = 0.1
    """f_i start as N(0, std²): small and random, so φ starts near its bias and views are not all equal."""
    gsfl: GSFLConfig = field(default_factory=GSFLConfig)
    checkpoint_every: int = 5000
    backend: Backend = "auto"
    seed: int = 0


@dataclass
class QueryConfig:
    """Relevancy decoding (paper §Querying; LangSplat's canonical phrases)."""

    temperature: float = 0.1
    """T in softmax(φ·e/T); 0.1 equals LangSplat's scale of 10 for unit vectors."""
    foreground_threshold: float = 0.5
    """f_fg: a pixel or Gaussian belongs to the query when its relevancy exceeds this."""
    canonical_phrases: Tuple[str, ...] = ("object", "things", "stuff", "texture")
    min_opacity: float = 0.05
    """3D selection and localization ignore Gaussians more transparent than this: they barely contribute to
    any render, so their features get almost no gradient and carry no evidence."""
    device: str = "auto"
    """Where rendering and decoding run: `auto` = CUDA when available, else CPU."""
    backend: Backend = "auto"
    """Rasterizer backend for rendering the feature maps."""


@dataclass
class PriorsConfig:
    """2D priors from photos: masks, tracking, descriptions."""

    masks: str = "sam2"
    """`sam2:<checkpoint>`, `sam:<checkpoint>`, `import-deva:<dir>` or `import-gg:<dir>`."""
    describer: str = "file"
    """`qwen3-vl:<path>`, `openai:<base_url>` or `file:<json>`."""
    detect_every: int = 5
    iou_merge: float = 0.5
    views_per_track: int = 8
    prompt: str = "Name the outlined object in a short noun phrase (at most five words). Answer with the phrase only."
    temperature: float = 0.2
    max_retries: int = 4
    timeout_s: float = 60.0


@dataclass
class PipelineConfig:
    """Every stage's config: what a run folder records as `config.json`."""

    data: DataConfig = field(default_factory=DataConfig)
    geometry: GeometryConfig = field(default_factory=GeometryConfig)
    text_encoder: TextEncoderConfig = field(default_factory=TextEncoderConfig)
    anchors: AnchorConfig = field(default_factory=AnchorConfig)
    semantic: SemanticConfig = field(default_factory=SemanticConfig)
    query: QueryConfig = field(default_factory=QueryConfig)
    priors: PriorsConfig = field(default_factory=PriorsConfig)


def paper_preset() -> PipelineConfig:
    """The paper's settings: 30k geometry and 20k semantic iterations."""
    return PipelineConfig()


def demo_preset() -> PipelineConfig:
    """Small and fast, for the embedded 160×120 demo scene on a laptop CPU."""
    cfg = PipelineConfig()
    cfg.geometry = dataclasses.replace(
        cfg.geometry,
        iterations=1500,
        sh_degree=1,
        sh_degree_interval=500,
        checkpoint_every=500,
        densify=dataclasses.replace(
            cfg.geometry.densify, refine_start_iter=200, refine_stop_iter=1000, refine_every=100, reset_every=100_000
        ),
    )
    cfg.semantic = dataclasses.replace(
        cfg.semantic,
        iterations=1500,
        checkpoint_every=500,
        lr_features=1e-2,
        gsfl=dataclasses.replace(cfg.semantic.gsfl, anchor_every=100),
    )
    return cfg


PRESETS = {"paper": paper_preset, "demo": demo_preset}


def preset(name: str) -> PipelineConfig:
    """Return a fresh copy of the named preset."""
    if name not in PRESETS:
        from sadgs.errors import SadgsError

        raise SadgsError(f"unknown preset {name!r} (choose one of: {', '.join(PRESETS)})")
    return PRESETS[name]()


def to_dict(cfg: object) -> dict:
    """A JSON-ready dict of a config dataclass."""
    return dataclasses.asdict(cfg)  # type: ignore[arg-type]


def from_dict(cls: type, data: dict):
    """Rebuild a (nested) config dataclass from `to_dict` output, ignoring unknown keys from newer versions."""
    kwargs = {}
    hints = {f.name: f for f in dataclasses.fields(cls)}
    import typing

    types = typing.get_type_hints(cls)
    for name, value in data.items():
        if name not in hints:
            continue
        tp = types[name]
        if dataclasses.is_dataclass(tp) and isinstance(value, dict):
            kwargs[name] = from_dict(tp, value)
        elif isinstance(value, list):
            kwargs[name] = tuple(value)
        else:
            kwargs[name] = value
    return cls(**kwargs)
