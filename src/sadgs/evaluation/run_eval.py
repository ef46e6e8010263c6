"""`sadgs eval RUN`: score a trained run with a published protocol, and the decoding sweep over T and f_fg.

Each labelled frame is rendered once at the label resolution (frame_N is the camera at index N − 1 of the
name-sorted cameras; its intrinsics are scaled when the label size differs from the camera's). The d-dim
feature maps are kept, so that the sweep decodes them again at every temperature T through φ's folded fast
path and rescoring at every f_fg costs no render. Relevancy maps are scored by the protocol code of
`sadgs.evaluation.protocols`, the same code `sadgs eval-maps` uses on other methods' maps.

Outputs: `RUN/eval/<protocol>.json` (totals as the query mean and the frame mean, see
`sadgs.evaluation.aggregation`; per query; per frame), `RUN/eval/<protocol>.md` (the markdown tables that go
into `RUN/report.md`), and with `--sweep` `RUN/eval/<protocol>_sweep.{json,png}`.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, Optional, Sequence

import numpy as np
import tyro

from sadgs.config import (
    DecodingConfig,
    EvaluationConfig,
    FrameSelection,
    PipelineConfig,
    RuntimeConfig,
    SweepConfig,
)
from sadgs.query.cameras import camera_at_size

if TYPE_CHECKING:
    import torch

    from sadgs.runtime import Runtime

    from sadgs.evaluation.labels import FrameLabels
    from sadgs.evaluation.protocols import Protocol, ProtocolResult
    from sadgs.query.field import SemanticField
    from sadgs.scene.types import Camera, Scene




def eval_stage_name(protocol: str) -> str:
    """The manifest entry of one protocol's evaluation (several protocols can score the same run)."""
    return f"eval-{protocol}"


def frames_to_cameras(
    frames: Sequence["FrameLabels"], cameras: Sequence["Camera"], which: FrameSelection, labels: Path
) -> list[tuple["FrameLabels", "Camera"]]:
    """Pair each labelled frame with its camera (index into the sorted cameras), keeping the chosen split."""
    from sadgs.errors import SadgsError, input_error

    pairs = []
    for frame in frames:
        if not 0 <= frame.index < len(cameras):
            raise input_error(
                labels / frame.name,
                f"labels frame index {frame.index + 1} but the scene has {len(cameras)} cameras",
                "the labels belong to another scene (frame_N is the N-th image sorted by name)",
            )
        camera = cameras[frame.index]
        if which == "all" or camera.split == which:
            pairs.append((frame, camera))
    if not pairs:
        raise SadgsError(f"{labels}: none of the {len(frames)} labelled frames is a {which} view (use --frames all)")
    return pairs


def check_labels(protocol_name: str, labels: Path, scene: "Scene", which: FrameSelection) -> None:
    """Read and pair the labels with the scene's cameras, so a bad label folder fails before any training."""
    from sadgs.evaluation.protocols import get_protocol, read_protocol_labels

    protocol = get_protocol(protocol_name)
    size = (scene.cameras[0].height, scene.cameras[0].width)
    frames = read_protocol_labels(protocol, labels, size if protocol.labels != "lerf" else None)
    frames_to_cameras(frames, scene.cameras, which, labels)


@dataclass
class RenderedLabels:
    """The selected label frames with their rendered feature maps, decodable at any temperature."""

    frames: list["FrameLabels"]
    cameras: list["Camera"]
    features: list["torch.Tensor"]
    """(H, W, d) per frame at the label resolution."""
    categories: list[str]
    query_embeddings: np.ndarray

    def decode(self, field_: "SemanticField", temperature: float) -> dict[str, np.ndarray]:
        """Frame name → (Q, H, W) float32 relevancy of every category at temperature T, with the field's
        relevancy mode."""
        folded = field_.fold(self.query_embeddings, temperature)
        return {f.name: folded(feats).cpu().numpy().astype(np.float32) for f, feats in zip(self.frames, self.features)}

    def maps_for(self, maps: dict[str, np.ndarray]):
        index = {c: i for i, c in enumerate(self.categories)}
        return lambda frame, category: maps[frame.name][index[category]]


def render_label_frames(
    field_: "SemanticField", pairs: Sequence[tuple["FrameLabels", "Camera"]], progress: bool = True
) -> RenderedLabels:
    from tqdm import tqdm

    categories: list[str] = []
    for frame, _ in pairs:
        categories += [c for c in frame.categories if c not in categories]
    embeddings = field_.encoder.encode(categories)
    features = []
    for frame, camera in tqdm(pairs, desc="eval: render features", unit="frame", disable=not progress):
        features.append(field_.render_features(camera_at_size(camera, frame.height, frame.width)))
    return RenderedLabels([f for f, _ in pairs], [c for _, c in pairs], features, categories, embeddings)


def sweep_grid(
    field_: "SemanticField", rendered: RenderedLabels, protocol: "Protocol", sweep: SweepConfig, progress: bool = True
) -> dict[str, Any]:
    """mIoU over (T, mask threshold) with the threshold in place of the protocol's; localization per T."""
    from tqdm import tqdm

    from sadgs.evaluation.protocols import score_frames

    miou = np.zeros((len(sweep.temperatures), len(sweep.mask_thresholds)))
    localization: list[Optional[float]] = []
    for i, temperature in enumerate(tqdm(sweep.temperatures, desc="eval: sweep T", disable=not progress)):
        maps_for = rendered.maps_for(rendered.decode(field_, temperature))
        for j, threshold in enumerate(sweep.mask_thresholds):
            variant = dataclasses.replace(protocol, threshold=float(threshold), localization=protocol.localization and j == 0)
            result = score_frames(variant, rendered.frames, maps_for, progress=False)
            miou[i, j] = result.miou
            if j == 0:
                localization.append(result.localization_accuracy)
    best = np.unravel_index(int(np.argmax(miou)), miou.shape)
    return {
        "protocol": protocol.name,
        "temperatures": list(sweep.temperatures),
        "mask_thresholds": list(sweep.mask_thresholds),
        "miou": miou.tolist(),
        "miou_axes": "miou[i][j] at temperatures[i], mask_thresholds[j]",
        "localization_accuracy": localization,
        "best": {"temperature": sweep.temperatures[best[0]], "mask_threshold": sweep.mask_thresholds[best[1]],
                 "miou": float(miou[best])},
        "protocol_threshold": protocol.threshold,
    }


def plot_sweep(path: Path, grid: dict[str, Any]) -> None:
    """The paper's decoding-robustness contour: mIoU (%) over log T and the mask threshold."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from sadgs.io import write_figure

    temps = np.asarray(grid["temperatures"], float)
    thresholds = np.asarray(grid["mask_thresholds"], float)
    miou = 100.0 * np.asarray(grid["miou"], float)
    fig, ax = plt.subplots(figsize=(5.2, 4.0), dpi=120)
    if len(temps) > 1 and len(thresholds) > 1:
        filled = ax.contourf(temps, thresholds, miou.T, levels=12, cmap="viridis")
        lines = ax.contour(temps, thresholds, miou.T, levels=6, colors="white", linewidths=0.6)
        ax.clabel(lines, fmt="%.0f", fontsize=7)
    else:
        filled = ax.scatter(np.repeat(temps, len(thresholds)), np.tile(thresholds, len(temps)), c=miou.ravel(), cmap="viridis")
    fig.colorbar(filled, ax=ax, label="mIoU (%)")
    ax.set_xscale("log")
    ax.set_xlabel("decoding temperature T")
    ax.set_ylabel("mask threshold (protocol: 0.4)")
    best = grid["best"]
    ax.plot([best["temperature"]], [best["mask_threshold"]], "r*", markersize=10, label=f"best {100 * best['miou']:.1f}")
    ax.legend(loc="lower right", fontsize=7)
    ax.set_title(f"{grid['protocol']}: mIoU over T and the mask threshold")
    fig.tight_layout()
    write_figure(path, fig)


def result_markdown(result: "ProtocolResult", frames: FrameSelection, temperature: float, relevancy: str = "canonical") -> str:
    from sadgs.evaluation.report import category_table, summary_table

    return (
        f"### {result.protocol} ({frames} labelled frames, T = {temperature:.3g}, {relevancy} relevancy)\n\n"
        + summary_table([result]) + "\n" + category_table(result)
    )


def evaluate_run(
    run_dir: Path,
    protocol_name: str,
    labels: Path,
    frames: FrameSelection = "all",
    cfg: PipelineConfig | None = None,
    runtime: Runtime | None = None,
    sweep: SweepConfig | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Score the run's semantic field on the label frames; returns the summary (and the sweep grid).

    `cfg` defaults to the run's recorded config (its decoding temperature and canonical phrases), `runtime`
    to its resolved runtime section."""
    from sadgs.errors import SadgsError, input_error
    from sadgs.evaluation.protocols import get_protocol, read_protocol_labels, score_frames
    from sadgs.io import write_json, write_text
    from sadgs.query.field import SemanticField
    from sadgs.run_folder import RunFolder
    from sadgs.runtime import start_runtime

    protocol = get_protocol(protocol_name)
    if sweep is not None and protocol.closed_set:
        raise SadgsError(f"--sweep varies the mask threshold, which the closed-set protocol {protocol.name!r} does not have")
    labels = Path(labels)
    if not labels.is_dir():
        raise input_error(labels, "labels folder not found", "pass the folder of frame_*.json (LERF-OVS) or the 3D-OVS scene")
    if cfg is None:
        if not Path(run_dir).is_dir():
            raise input_error(run_dir, "run folder not found")
        cfg = RunFolder(run_dir).load_config()
    runtime = runtime or start_runtime(cfg.runtime)
    field_ = SemanticField.open(Path(run_dir), cfg, runtime)
    temperature = field_.temperature
    size = (field_.cameras[0].height, field_.cameras[0].width)
    label_frames = read_protocol_labels(protocol, labels, size if protocol.labels != "lerf" else None)
    pairs = frames_to_cameras(label_frames, field_.cameras, frames, labels)
    run = field_.run
    out_dir = run.root / "eval"
    with run.stage(eval_stage_name(protocol.name)) as record:
        rendered = render_label_frames(field_, pairs, progress)
        maps_for = rendered.maps_for(rendered.decode(field_, temperature))
        result = score_frames(protocol, rendered.frames, maps_for, progress=progress)
        summary = {"protocol": protocol.name, "description": protocol.summary, "labels": labels.resolve(),
                   "frames_selection": frames, **field_.decoding_summary(),
                   "canonical_phrases": list(cfg.decoding.canonical_phrases), "encoder": field_.encoder.name,
                   **result.to_dict()}
        if sweep is not None:
            grid = sweep_grid(field_, rendered, protocol, sweep, progress)
            write_json(record.output(out_dir / f"{protocol.name}_sweep.json"), grid)
            plot_sweep(record.output(out_dir / f"{protocol.name}_sweep.png"), grid)
            summary["sweep"] = grid
        write_text(record.output(out_dir / f"{protocol.name}.md"), result_markdown(result, frames, temperature, cfg.decoding.relevancy))
        write_json(record.output(out_dir / f"{protocol.name}.json"), summary)
        record.metrics.update({k: v for k, v in result.summary().items() if k != "protocol"}, labels=str(labels.resolve()),
                              frames_selection=frames, temperature=temperature, relevancy=cfg.decoding.relevancy)
    return summary


@dataclass
class EvalCommand:
    """Score a run's semantic field with a published protocol: render the label frames, decode relevancy per
    labelled query with the run's temperature and canonical phrases, score; optionally sweep T and the mask
    threshold. Labels, protocol and frames default to those the run was evaluated with."""

    run_dir: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="RUN")]
    """Run folder with a complete semantic stage."""
    sweep: bool = False
    """Also score mIoU over the grid --sweep-grid.temperatures × --sweep-grid.mask-thresholds."""
    sweep_grid: SweepConfig = field(default_factory=SweepConfig)
    evaluation: Annotated[EvaluationConfig, tyro.conf.OmitArgPrefixes] = field(default_factory=EvaluationConfig)
    runtime: RuntimeConfig = field(default_factory=RuntimeConfig)
    decoding: DecodingConfig = field(default_factory=DecodingConfig)

    def run(self) -> int:
        from sadgs.config import with_sections
        from sadgs.errors import SadgsError
        from sadgs.run_folder import RunFolder

        cfg = with_sections(RunFolder(self.run_dir).load_config(), self)
        evaluation = cfg.evaluation
        if evaluation.labels is None:
            raise SadgsError(f"{self.run_dir}: the run has no evaluation labels recorded (pass --labels DIR)")
        summary = evaluate_run(self.run_dir, evaluation.protocol, evaluation.labels, evaluation.frames, cfg,
                               sweep=self.sweep_grid if self.sweep else None)
        print((self.run_dir / "eval" / f"{summary['protocol']}.md").read_text())
        if "sweep" in summary:
            best = summary["sweep"]["best"]
            print(f"sweep: best mIoU {100 * best['miou']:.2f}% at T={best['temperature']:g}, mask threshold "
                  f"{best['mask_threshold']:g} → {self.run_dir / 'eval' / (summary['protocol'] + '_sweep.png')}")
        print(f"wrote {self.run_dir / 'eval' / (summary['protocol'] + '.json')}")
        return 0
