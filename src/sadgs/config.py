"""Typed configs for every stage, with the paper's defaults, and the presets `paper`, `offline` and `demo`.

This module is the only place where the paper's hyperparameters are written down. Every field can be
overridden on the command line (tyro turns `GeometryConfig.iterations` into `--geometry.iterations`).
The field defaults are the paper's, except the models, which default to what pip installs (the MiniLM text
space, the capture's own tracks and descriptions); `paper_preset` names the paper's models. Where sadgs
differs from the paper or fills a gap it leaves: docs/paper-deviations.md.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional, Tuple

from sadgs.errors import input_error
from sadgs.typed import SettingError, build

Backend = Literal["auto", "torch", "cpu", "gsplat"]
PresetName = Literal["paper", "offline", "demo"]
ProtocolName = Literal["lerf-ovs", "lerf-ovs-v2", "mip360-gags", "3d-ovs", "3d-ovs-v2"]
"""The published protocols of `evaluation.protocols.PROTOCOLS`, spelled out so that `--protocol` lists them."""
FrameSelection = Literal["all", "train", "test"]


@dataclass
class RuntimeConfig:
    """Where every stage runs: one device, one rasterizer backend, one thread count (see `sadgs.runtime`)."""

    device: str = "auto"
    """`auto` (the first CUDA GPU when torch sees one, else the CPU), `cpu`, `cuda` or `cuda:N`."""
    backend: Backend = "auto"
    """Rasterizer: `auto` (gsplat on CUDA, the native cpu kernel on the CPU), `torch`, `cpu` or `gsplat`."""
    threads: int = 0
    """CPU threads for torch and the native kernel; 0 = torch's default (all cores)."""
    deterministic: bool = False
    """Sum the native CPU kernel's gradients in a fixed order, so two runs give identical numbers."""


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
class TriangulationConfig:
    """Sparse points from the known poses with COLMAP (pycolmap): SIFT on the CPU, matching, then COLMAP's
    point triangulator with every pose held fixed. Used by `--geometry.init triangulate` (and `auto` on a
    capture without points) and by `sadgs points`; everything goes to RUN/points/."""

    max_image_size: int = 1000
    """SIFT runs on the training images shrunk so that their longer side is at most this many pixels (never
    enlarged); the points are found at this working resolution."""
    max_features: int = 4096
    """SIFT features kept per image (the strongest)."""
    matching: Literal["auto", "exhaustive", "sequential", "frustum"] = "auto"
    """Which image pairs are matched: `exhaustive` (all), `sequential` (each image with the next `neighbors`
    in name order, like COLMAP's sequential matcher), `frustum` (each image with the `neighbors` images whose
    view frustums, computed from the known poses, overlap it most). `auto`: exhaustive when that is no more
    pairs than the frustum rule (at most 2·neighbors + 1 images), sequential when the name order is a camera
    path (each image's successor is among its `neighbors` most overlapping), otherwise frustum."""
    neighbors: int = 10
    """Partners per image for `sequential` and `frustum` (COLMAP's sequential matcher overlaps 10)."""
    min_points: int = 100
    """Fewer triangulated points than this (a textureless scene): frustum samples are added to them, with a
    one-line warning."""
    max_epipolar_error: float = 4.0
    """The median distance (pixels at the working resolution) of the matched features from the epipolar lines
    that the known poses predict, above which poses and images disagree (a one-line error). 4 px is COLMAP's
    two-view RANSAC threshold: matches it verified lie within it of their own two-view geometry."""


@dataclass
class PosesConfig:
    """Camera poses from the images alone: structure from motion with COLMAP (pycolmap) for `sadgs poses` and
    the `poses` stage of `sadgs run` on a folder of photos or a video. SIFT, matching and COLMAP's incremental
    mapper with COLMAP's own option defaults (pycolmap 4.2), except where a field says otherwise."""

    max_image_size: int = 1000
    """SIFT runs on the images shrunk so that their longer side is at most this many pixels (never enlarged);
    the keypoints are stored at the full size, the poses are found for the full-size images. 1000 is the
    issue's working size (COLMAP's own default is 3200)."""
    max_features: int = 8192
    """SIFT features kept per image, the strongest (COLMAP's `SiftExtraction.max_num_features`)."""
    matching: Literal["auto", "exhaustive", "sequential"] = "auto"
    """Which pairs are matched: `exhaustive` (all), `sequential` (each image with the next `overlap` in name
    order, which for a video is time order, and with its quadratic neighbours, plus the loop pass of
    `loop_every`). `auto`: sequential for a video; for photos, whose order says nothing, exhaustive up to
    `exhaustive_max` images and sequential above."""
    exhaustive_max: int = 50
    """The most photos `auto` matches exhaustively. Exhaustive matching costs (n − 1)/2 pairs per image, growing
    with n; at 50 that is 24.5, twice the sequential rule's 12 or so: beyond it the cost per image keeps growing
    (COLMAP's automatic reconstructor, made for a GPU, matches exhaustively below 200)."""
    overlap: int = 10
    """Sequential partners per image (COLMAP's `SequentialMatching.overlap`)."""
    quadratic_overlap: bool = True
    """Also match each image with the ones 2, 4, 8, ... 2^(overlap-1) after it (COLMAP's
    `SequentialMatching.quadratic_overlap`)."""
    loop_every: int = 10
    """Sequential matching also matches every `loop_every`-th image with all the others of that subset, so a
    path that comes back to where it started is closed. It stands in for COLMAP's vocabulary-tree loop
    detection, which needs a vocabulary file from the internet; 10 is COLMAP's `loop_detection_period`.
    0 = no loop pass."""
    camera_model: Literal["SIMPLE_RADIAL", "RADIAL", "OPENCV", "SIMPLE_PINHOLE", "PINHOLE"] = "SIMPLE_RADIAL"
    """The COLMAP camera model solved for (COLMAP's default); the images written are undistorted to PINHOLE."""
    single_camera: bool = True
    """One camera shared by every image (a video, or photos from one camera at one zoom), which also requires
    one image size; False gives each image its own (COLMAP's default, for photos from mixed cameras)."""
    focal_factor: float = 1.2
    """Without an EXIF focal length, the focal length starts at this times the longer image side (COLMAP's
    `ImageReader.default_focal_length_factor`); with one, the EXIF value is the prior."""
    min_registered: float = 0.5
    """Fewer registered images than this share of the input is an error (the images hardly overlap); above it
    the unregistered ones are left out with a warning. Below half, most of the capture would be lost."""
    frames: int = 300
    """A video is cut into this many equal segments and the sharpest frame of each (variance of the Laplacian)
    is kept, so blurred frames are skipped (nerfstudio's `ns-process-data video` targets 300 frames)."""


InitName = Literal["auto", "sparse", "triangulate", "frustum", "random"]


@dataclass
class GeometryConfig:
    """RGB 3DGS training (paper: 30k iterations with the 3DGS defaults)."""

    iterations: int = 30_000
    sh_degree: int = 3
    sh_degree_interval: int = 1000
    """Raise the active SH degree by one every this many iterations."""
    ssim_lambda: float = 0.2
    init: InitName = "auto"
    """Where the initial Gaussians come from: `sparse` (the capture's own points; an error without them),
    `triangulate` (points triangulated from the known poses into RUN/points/, see `triangulation`; frustum
    samples are added when too few are found), `frustum` (points along the training cameras' rays between
    their near and far bounds, coloured by the pixels), `random` (uniform in the box around the cameras, kept
    where a camera sees them). `auto`: `sparse` when the capture has points, else `triangulate`."""
    init_opacity: float = 0.1
    init_knn: int = 3
    init_random_points: int = 100_000
    """Points drawn by the `random` and `frustum` initialisations (and the frustum top-up of too few
    triangulated points), at most `init_max_share` of the Gaussian cap."""
    init_max_share: float = 0.5
    """The initial Gaussians are at most this share of `densify.max_gaussians` (a random subset beyond it), so
    densification can at least double them: at or above the cap it never acts."""
    triangulation: TriangulationConfig = field(default_factory=TriangulationConfig)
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
    seed: int = 0
    from_ply: Optional[Path] = None
    """Import this trained 3DGS PLY (graphdeco, gsplat or splatfacto export) as the geometry instead of
    training one; it must lie in the capture's frame."""


@dataclass
class TextEncoderConfig:
    """The text space of the anchors and queries."""

    name: str = "minilm"
    """`minilm` (384-d, installed by pip), `openclip:<arch>/<pretrained tag or checkpoint file>` (the paper's
    CLIP is `openclip:ViT-B-16/laion2b_s34b_b88k`, 512-d), or `hf-clip:<model dir>`. Weights are read from
    local files only."""
    batch_size: int = 64


@dataclass
class AnchorConfig:
    """Consensus anchors (paper §SAD)."""

    tau: float = 0.70
    """Keep a description when cos(z, mean) > tau (the paper gives no value; 0.70 is MiniLM's: measure yours with
    `benchmarks/anchor_tau.py`, see docs/paper-deviations.md)."""
    similarity_mark: float = 0.70
    """Anchor pairs above this cosine are marked in the ambiguity figure (the paper's 0.70)."""


@dataclass
class GSFLConfig:
    """Geo-Semantic Feedback Loop (paper §GSFL, Algorithm 1)."""

    enabled: bool = True
    depth_term: Literal["absolute", "relative"] = "absolute"
    """Geometric factor of C = (1+cos)/2 · g: `absolute` g = exp(−depth_lambda·|∇D|), the paper's (|∇D| in scene
    units per pixel); `relative` g = exp(−relative_depth_lambda·|∇D|/D), the same at any scene scale."""
    depth_lambda: float = 0.1
    """λ of the `absolute` term (the paper's 0.1)."""
    relative_depth_lambda: float = 0.55
    """λ of the `relative` term (`benchmarks/gsfl_depth_scale.py` on bird; docs/paper-deviations.md)."""
    warmup_fraction: float = 0.25
    """GSFL starts after this fraction of the semantic iterations (paper: 5000 of 20000)."""
    ramp_fraction: float = 0.5
    """τ_conf ramps over this fraction of the semantic iterations (paper: 10000 of 20000)."""
    tau_conf_start: float = 0.50
    tau_conf_end: float = 0.65
    tau_acc: float = 0.60
    margin: float = 0.05
    anchor_every_fraction: float = 0.025
    """Anchor EMA period Δ_anc as a fraction of the semantic iterations (paper: 500 of 20000), so a run of
    any length makes the paper's number of EMA updates."""
    anchor_every: Optional[int] = None
    """Δ_anc in iterations; set, it overrides `anchor_every_fraction`."""
    anchor_momentum: float = 0.999
    gate1: bool = True
    gate2: bool = True
    gate3: bool = True
    anchor_ema: bool = True
    gates: Literal["paper", "adaptive"] = "paper"
    """`paper`: Algorithm 1's tests with the fixed τ_conf, τ_acc and δ, relabelling only to another anchor.
    `adaptive`: the same tests with thresholds taken from the run: Gate 1 on C rescaled between what a pixel of
    its label's nearest other target scores and 1, a margin per pair of targets from their distance and each
    class's similarity spread in the view, and the background as a relabel target for pixels connected to a depth
    silhouette (docs/gsfl.md, "Adaptive gates")."""
    adaptive_without: Tuple[Literal["relative-gate1", "pair-margin", "background"], ...] = ()
    """`adaptive` only: the parts switched off, for the ablation (`relative-gate1`, `pair-margin`: the paper's
    τ_conf test or δ instead; `background`: no relabelling to background)."""
    silhouette_angle: float = 80.0
    """`adaptive` background target: a depth step is a silhouette when it is steeper than a surface seen this many
    degrees from its normal, |∇D|/D > tan(angle)/f with f the focal length in pixels."""
    rounds: int = 3
    """`lift` only: relabelling rounds (render π per training view, score, gate, recompute the votes from M');
    τ_conf ramps from `tau_conf_start` to `tau_conf_end` over them (3: the start, middle and end of the paper's
    ramp)."""


@dataclass
class SemanticConfig:
    """Semantic field training with frozen geometry (paper: 20k iterations)."""

    method: Literal["distill", "lift"] = "distill"
    """`distill`: the paper's SAD training of per-Gaussian features and φ (`iterations` Adam steps). `lift`: the
    anchors put on the Gaussians in closed form, each Gaussian's blending-weight votes over the tracked masks
    (one render and backward pass per training view; GSFL as `gsfl.rounds` relabelling rounds)."""
    lift_objects: int = 8
    """`lift`: the strongest objects kept per Gaussian (its distribution π renormalised over them)."""
    iterations: int = 20_000
    feature_dim: int = 16
    hidden_dim: int = 128
    targets: Literal["anchor", "per-view"] = "anchor"
    """`anchor`: consensus anchors (SAD). `per-view`: each view's own description embedding (baseline)."""
    lr_features: float = 2.5e-3
    lr_head: float = 1e-3
    init_feature_std: float = 0.1
    """f_i start as N(0, std²): small and random, so φ starts near its bias and views are not all equal."""
    background_weight: float = 0.0
    """Weight of a term that pulls the tracker's background pixels (id 0) to `background_phrases` with the same
    distance as L_sad; 0 is the paper's loss exactly (foreground only)."""
    background_phrases: Tuple[str, ...] = ("background",)
    """What the background term pulls the background to: the normalised mean of these phrases' embeddings."""
    background_samples: int = 4096
    """Background pixels drawn (uniformly, with replacement) per iteration for that term: an unbiased mean
    at a fixed cost, instead of running φ on the whole background."""
    gsfl: GSFLConfig = field(default_factory=GSFLConfig)
    checkpoint_every: int = 5000
    seed: int = 0


@dataclass
class DecodingConfig:
    """How a rendered feature becomes a relevancy (paper §Querying; LangSplat's canonical phrases)."""

    temperature: Optional[float] = 0.1
    """T in softmax(φ·e/T); 0.1 equals LangSplat's scale of 10 for unit vectors. None: derived from the run's
    anchors and descriptions (docs/queries.md, "Calibration derived from the run"); a number overrides that."""
    canonical_phrases: Tuple[str, ...] = ("object", "things", "stuff", "texture")
    """The phrases a query is compared against: r = min over them of the pairwise softmax."""
    relevancy: Literal["canonical", "scene"] = "canonical"
    """`canonical`: the query against the canonical phrases only (LangSplat's rule, the published protocols');
    `scene`: a pixel must also look more like an anchor the query names than like the anchors it matches
    clearly worse than its best one (docs/queries.md, "Scene-aware relevancy")."""
    negative_margin: float = 0.2
    """Scene-aware mode: an anchor is a negative when the query's cosine to it is below its best anchor's by
    more than this many standard deviations of the cosines between the run's distinct anchors."""


@dataclass
class QueryConfig:
    """What a query selects from the relevancy: its 2D masks and its 3D Gaussians."""

    relevancy_threshold: Optional[float] = 0.5
    """A pixel belongs to the query's mask (which the 3D extraction uses with `extract_masks threshold`) when its
    relevancy exceeds this.
    None: derived from the run's anchors and descriptions with the temperature (docs/queries.md, "Calibration derived from the run")."""
    min_opacity: float = 0.05
    """3D selection and localization ignore Gaussians more transparent than this: they barely contribute to
    any render, so their features get almost no gradient and carry no evidence."""
    image_size: int = 512
    """Long side (pixels) at which `sadgs query` renders its views (RGB and relevancy, rendered at this size,
    not upscaled); views larger than this keep their own size."""
    figure_views: int = 3
    """Views side by side in each query's figure (RGB with the mask outline, relevancy, mask)."""
    object_views: int = 3
    """`sadgs query` also extracts each query's object in 3D (as `sadgs export` does) and renders it alone from
    this many of the query's views into `object.png`; 0 skips the extraction."""
    extract_masks: Literal["scene", "threshold"] = "scene"
    """The 2D masks whose blending weight the 3D extraction (`sadgs export`, `sadgs query`'s object) counts.
    `scene`: a pixel of a training view belongs to the query's mask when its relevancy lies above
    `extract_level` of the way from the query's lowest to its highest relevancy over all training views, so
    every object the field ranks above the rest somewhere gets a mask, whatever range its scores span, and a view
    without it stays empty; a pixel at or below relevancy 0.5 (no more like the query than its best competitor)
    never does. `threshold`: the masks of `sadgs query` (relevancy > `relevancy_threshold`)."""
    extract_level: float = 0.7
    """With `extract_masks scene`: the share of the query's relevancy range a pixel must pass. 0.7 is the
    LERF-OVS protocol's mask rule (clip(2o − 1, 0, 1) > 0.4 on the min-max normalised map o, LangSplat's
    `eval.sh`), applied over the training views together instead of one view at a time."""
    extract_share: float = 0.6
    """3D extraction (`sadgs export`, the viewer's export): a Gaussian belongs to the object when at least this
    share of its blending weight over the training views falls inside the query's 2D masks. Above a bare
    majority, so the support's Gaussians at an object's foot, which the masks' soft edge takes in some views,
    stay out (chosen on development runs: docs/defaults.md)."""
    extract_min_weight: float = 1.0
    """3D extraction drops Gaussians whose blending weight summed over the training views is below this (one
    fully covered pixel): never seen, their features are unconstrained."""
    extract_neighbour_scale: float = 2.0
    """3D extraction keeps the connected part around the best match, linking two Gaussians whose centres are
    closer than this many times the sum of their largest standard deviations (their 2σ ellipsoids touch)."""


@dataclass
class EvaluationConfig:
    """What a run is scored on: its labels, the protocol and which labelled frames count."""

    labels: Optional[Path] = None
    """LERF-OVS label folder (frame_*.json) or 3D-OVS scene folder; none = the run is not evaluated."""
    protocol: ProtocolName = "lerf-ovs"
    """The published protocol to score with (see docs/evaluation.md)."""
    frames: FrameSelection = "all"
    """Which labelled frames to score: all, or only those whose camera is a train or test view."""


@dataclass
class SweepConfig:
    """The decoding sweep of `sadgs eval --sweep` (the paper's robustness contour over T and f_fg)."""

    temperatures: Tuple[float, ...] = (0.02, 0.05, 0.1, 0.2, 0.5, 1.0)
    """Decoding temperatures T, log-spaced around the default 0.1: the relevancy saturates below 0.05 and
    flattens towards 0.5 above 0.5."""
    mask_thresholds: Tuple[float, ...] = (0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
    """f_fg values that replace the protocol's fixed mask threshold (0.4 for LERF-OVS) on the
    min-max-normalised, clip(2x − 1) map: the whole open interval in steps of 0.1."""


@dataclass
class PriorsConfig:
    """2D priors from photos: masks, tracking, descriptions."""

    masks: str = "auto"
    """`sam2:<checkpoint>[,<config>]`, `sam:<checkpoint>`, `import-deva:<dir>` or `import-gg:<dir>`; a bare
    `import-gg` / `import-deva` reads the scene's `object_mask/` / `Annotations/`; `auto` takes the scene's
    own tracks when it has one of those folders, else asks for a spec."""
    describer: str = "auto"
    """`qwen3-vl:<path>`, `openai:<base_url>` or `file:<json>`; a bare `file` reads the scene's
    `descriptions.json`; `auto` takes that file when the scene has one, else asks for a spec."""
    sam2_image_size: Optional[int] = None
    """Run SAM2 at this input size instead of its config's 1024 (a multiple of 64): faster and coarser,
    for small GPUs or CPUs. None keeps the released model's resolution."""
    video_checkpoint: Optional[str] = None
    """`<sam2 checkpoint>[,<config>]` of the video predictor when `masks` is `sam:`. Without it, SAM detects
    on every frame and ids are carried from frame to frame by IoU alone (no propagation)."""
    # ---- automatic mask generation (SAM / SAM2) ----
    points_per_side: int = 32
    """Prompt grid per side. 32 (1024 points) finds objects down to ~3% of the image side; crops add smaller."""
    points_per_batch: int = 64
    pred_iou_thresh: float = 0.7
    """Keep masks whose predicted IoU exceeds this. Below SAM's 0.88 default because small objects score
    lower (LangSplat also uses 0.7)."""
    stability_score_thresh: float = 0.85
    """Keep masks stable under a ±1 logit threshold shift (LangSplat's 0.85; SAM's default 0.95 drops thin
    and small objects)."""
    crop_n_layers: int = 1
    """One layer of 2×2 zoomed crops: each crop sees small objects at twice the resolution."""
    crop_n_points_downscale_factor: int = 2
    """Halve the prompt grid in the crop layer (the crops are smaller, so the density stays the same)."""
    box_nms_thresh: float = 0.7
    """The generator's own box NMS, within one crop."""
    min_mask_fraction: float = 1e-4
    """Drop masks smaller than this fraction of the image (52 px at 544×960): SAM's speckles."""
    max_mask_fraction: float = 0.9
    """Drop masks covering more than this fraction of the image: they are the whole frame, not an object."""
    nms_iou: float = 0.8
    """Mask NMS: a mask overlapping a higher-scoring kept mask with IoU above this is a duplicate."""
    nms_containment: float = 0.9
    """Mask NMS: a mask lying this much inside a higher-scoring kept mask is one of its parts, and would
    otherwise cut the object into two ids when painted on top."""
    nms_resolution: int = 256
    """Overlaps between masks are computed on a grid with this many cells along the longer side
    (box-averaged), so NMS is a few matrix products whatever the image size."""

    # ---- tracking ----
    detect_every: int = 5
    """Run the mask generator every k-th frame and propagate with SAM2's video predictor in between (DEVA's 5)."""
    iou_merge: float = 0.5
    """A detection whose IoU with a track's propagated mask is at least this continues that track."""
    max_missed_detections: int = 2
    """A propagated track that no detection confirms this many detection frames in a row is retired: the
    propagation has drifted onto something the detector does not see as an object."""
    reentry: bool = True
    """Give a re-detected object its old id back when it matches a retired track's last appearance by
    IoU (`iou_merge`); DEVA starts a new id (docs/paper-deviations.md)."""
    video_jump_ratio: float = 5.0
    """The images are treated as not a video (and re-ordered along a nearest-neighbour chain of camera
    centres) when a step between consecutive camera centres in name order exceeds this many times the
    median nearest-neighbour distance between centres (which, in a video, is the median step)."""

    # ---- descriptions ----
    views_per_track: int = 8
    """Representative views per track: the trajectory is cut in this many segments, largest view of each."""
    min_view_pixels: int = 64
    """Views where a track covers fewer pixels are not shown to the VLM (too small to name)."""
    crop_context: float = 0.25
    """The crop is the mask's box grown by this fraction on each side, so the VLM sees the surroundings."""
    crop_size: int = 448
    """The crop is resized so that its longer side has this many pixels (Qwen-VL works at 28-px patches)."""
    outline_color: Tuple[int, int, int] = (255, 0, 255)
    """The object's contour is drawn in this colour (magenta: rare in photos)."""
    outline_width: int = 3
    prompt: str = "Name the outlined object in a short noun phrase (at most five words). Answer with the phrase only."
    temperature: float = 0.2
    max_new_tokens: int = 24
    max_answer_words: int = 6
    """Answers with more words than this are not a short noun phrase: recorded in the log, view skipped."""
    vlm_model: Optional[str] = None
    """Model name for `openai:` servers; default: $SADGS_VLM_MODEL, else the first model the server lists.
    The API key is read from $OPENAI_API_KEY only, so that it never lands in a run's config.json."""
    max_retries: int = 4
    """Retries per request on timeouts, 5xx answers and connection errors."""
    timeout_s: float = 60.0
    backoff_s: float = 1.0
    """The n-th retry waits backoff_s · 2^(n-1) seconds."""
    cache_dir: Optional[str] = None
    """Where VLM answers are cached (default RUN/priors/vlm_cache); share it between runs to reuse answers."""


@dataclass
class PipelineConfig:
    """Every stage's config: what a run folder records as `config.json`."""

    preset: PresetName = "paper"
    """The preset these values started from."""
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    poses: PosesConfig = field(default_factory=PosesConfig)
    data: DataConfig = field(default_factory=DataConfig)
    geometry: GeometryConfig = field(default_factory=GeometryConfig)
    text_encoder: TextEncoderConfig = field(default_factory=TextEncoderConfig)
    anchors: AnchorConfig = field(default_factory=AnchorConfig)
    semantic: SemanticConfig = field(default_factory=SemanticConfig)
    decoding: DecodingConfig = field(default_factory=DecodingConfig)
    query: QueryConfig = field(default_factory=QueryConfig)
    evaluation: EvaluationConfig = field(default_factory=EvaluationConfig)
    priors: PriorsConfig = field(default_factory=PriorsConfig)


PAPER_TEXT_ENCODER = "openclip:ViT-B-16/laion2b_s34b_b88k"
"""The paper's 512-d CLIP text space, the OpenCLIP ViT-B/16 that LangSplat uses."""
PAPER_MASKS = "sam:sam_vit_h_4b8939.pth"
"""SAM ViT-H's release checkpoint, looked up in the weights folder (`sadgs.weights`)."""
PAPER_DESCRIBER = "qwen3-vl:Qwen3-VL-8B-Instruct"
"""A Qwen3-VL model folder in the weights folder (the paper names no size: docs/paper-deviations.md)."""


def paper_preset() -> PipelineConfig:
    """The paper's models and numbers: CLIP ViT-B/16 text space, SAM ViT-H masks, Qwen3-VL descriptions, 30k
    geometry and 20k semantic iterations, and the field defaults above for everything else."""
    cfg = PipelineConfig()
    cfg.text_encoder = dataclasses.replace(cfg.text_encoder, name=PAPER_TEXT_ENCODER)
    cfg.priors = dataclasses.replace(cfg.priors, masks=PAPER_MASKS, describer=PAPER_DESCRIBER)
    return cfg


MINILM_TEMPERATURE = 1.0
"""T for the MiniLM text space, where CLIP's T = 0.1 saturates the relevancy (measured with `sadgs eval
--sweep` on the demo's training views: docs/paper-deviations.md)."""
MINILM_RELEVANCY_THRESHOLD = 0.6
"""The mask threshold that goes with `MINILM_TEMPERATURE` (same source)."""


def offline_preset() -> PipelineConfig:
    """The paper's schedule with what pip installs: the MiniLM text space and its decoding values, and the
    capture's own tracks and descriptions (or the `--priors` specs given), for real captures on a laptop."""
    cfg = PipelineConfig(preset="offline")
    cfg.decoding = dataclasses.replace(cfg.decoding, temperature=MINILM_TEMPERATURE)
    cfg.query = dataclasses.replace(cfg.query, relevancy_threshold=MINILM_RELEVANCY_THRESHOLD)
    return cfg


def demo_preset() -> PipelineConfig:
    """Small, fast and deterministic, for the embedded 160×120 demo scene on a laptop CPU. Where each value
    comes from: docs/paper-deviations.md."""
    cfg = PipelineConfig(preset="demo", runtime=RuntimeConfig(deterministic=True))
    cfg.geometry = dataclasses.replace(
        cfg.geometry,
        iterations=800,
        sh_degree=1,
        sh_degree_interval=250,
        checkpoint_every=400,
        densify=dataclasses.replace(
            cfg.geometry.densify,
            refine_start_iter=100,
            refine_stop_iter=500,
            refine_every=100,
            reset_every=100_000,
            max_gaussians=10_000,
        ),
    )
    cfg.semantic = dataclasses.replace(
        cfg.semantic,
        iterations=600,
        checkpoint_every=200,
        lr_features=1e-2,
        gsfl=dataclasses.replace(cfg.semantic.gsfl, depth_term="relative"),
        background_weight=1.0,
    )
    cfg.decoding = dataclasses.replace(cfg.decoding, temperature=MINILM_TEMPERATURE)
    cfg.query = dataclasses.replace(cfg.query, relevancy_threshold=MINILM_RELEVANCY_THRESHOLD)
    return cfg


PRESETS = {"paper": paper_preset, "offline": offline_preset, "demo": demo_preset}


def preset(name: str) -> PipelineConfig:
    """Return a fresh copy of the named preset."""
    if name not in PRESETS:
        from sadgs.errors import SadgsError

        raise SadgsError(f"unknown preset {name!r} (choose one of: {', '.join(PRESETS)})")
    return PRESETS[name]()


SECTION_NAMES = tuple(f.name for f in dataclasses.fields(PipelineConfig) if f.name != "preset")
"""Fields of a command named like one of these take the preset's section (see `cli.py`)."""


def with_sections(base: PipelineConfig, command: object) -> PipelineConfig:
    """`base` with every config section that `command` carries (a field named like a section) put in."""
    return dataclasses.replace(base, **{name: getattr(command, name) for name in SECTION_NAMES if hasattr(command, name)})


def differences(old: object, new: object, prefix: str = "") -> list[str]:
    """`section.field old → new` for every leaf that differs between two configs (or config sections)."""
    changes: list[str] = []

    def walk(a: dict, b: dict, path: str) -> None:
        for key in a.keys() | b.keys():
            x, y = a.get(key), b.get(key)
            name = f"{path}.{key}" if path else key
            if isinstance(x, dict) and isinstance(y, dict):
                walk(x, y, name)
            elif x != y:
                changes.append(f"{name} {_show(x)} → {_show(y)}")

    walk(to_dict(old), to_dict(new), prefix)
    return sorted(changes)


def settings_to_resume(sections: list[tuple[str, object, dict]], checkpoint: Path) -> list:
    """For `--resume`: each (section name, the command line's section, the checkpoint's `to_dict` of it) gives
    the checkpoint's section, the settings a run continues with; the command-line settings that differ from
    them are named in one printed line (they are ignored). A section the checkpoint holds in a form this
    version cannot take is a one-line error naming the file and key."""
    try:
        saved = [build(type(current), stored, name) for name, current, stored in sections]
    except SettingError as exc:
        raise input_error(checkpoint, f"settings this sadgs cannot resume with ({exc})",
                          "rerun the stage without --resume") from None
    ignored = [change for (name, current, _), kept in zip(sections, saved) for change in differences(current, kept, name)]
    if ignored:
        print(f"resuming with the checkpoint's settings (command line → checkpoint): {', '.join(ignored)}")
    return saved


def _show(value: object) -> str:
    return "none" if value is None else str(list(value) if isinstance(value, tuple) else value)


def to_dict(cfg: object) -> dict:
    """A JSON-ready dict of a config dataclass (paths as strings, so a checkpoint holding it loads with
    `torch.load(weights_only=True)`)."""
    return dataclasses.asdict(cfg, dict_factory=lambda items: {k: str(v) if isinstance(v, Path) else v for k, v in items})
