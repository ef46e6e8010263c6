"""SAD and GSFL on the synthetic demo scene, end to end: held-out mIoU and GSFL's fixed/broken pixels. JSON out.

Starts from a run whose geometry is trained on the demo scene (`sadgs synth --out DEMO`, then
`sadgs geometry DEMO --out RUN --preset demo`). Makes a clean copy of the scene (same spec and seed with the
tracker and description noise switched off: identical images and geometry, exact masks), then for each
variant copies RUN's geometry into OUT/<variant> (pointed at the variant's scene), imports the priors
(`sadgs priors` with the scene's `object_mask/` and `descriptions.json`), trains `sadgs semantic` (from RUN's
recorded settings, the demo preset's) and scores the test views:

  - `lerf_ovs_miou`: the LERF-OVS protocol (`sadgs.evaluation`) on the scene's label JSONs of the test views;
  - `quick_miou`: IoU of relevancy > the run's relevancy threshold against the exact GT object ids, mean over
    (test view, object);
  - GSFL's ground-truth counts (`RUN/semantic/gsfl_truth.json`) and its final update rate.

Variants: clean SAD-only, noisy SAD-only, noisy SAD+GSFL, noisy per-view baseline.

    PYTHONPATH=src python benchmarks/semantic_demo.py DEMO RUN OUT [--device cpu] [--backend cpu] [--iterations N]
        [--variants ...]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch
import yaml

VARIANTS = {
    "clean-sad": ("clean", ["--semantic.gsfl.no-enabled"]),
    "noisy-sad": ("noisy", ["--semantic.gsfl.no-enabled"]),
    "noisy-sad-gsfl": ("noisy", []),
    "noisy-per-view": ("noisy", ["--semantic.targets", "per-view"]),
}


def sadgs(*args: str) -> None:
    result = subprocess.run([sys.executable, "-m", "sadgs", *args], capture_output=True, text=True)
    if result.returncode != 0:
        raise SystemExit(f"sadgs {' '.join(args)} failed:\n{result.stderr[-3000:]}")


def clean_scene(demo: Path, out: Path) -> Path:
    """The demo scene regenerated with every tracker noise off and no description outliers."""
    if (out / "synth.json").is_file():
        return out
    meta = json.loads((demo / "synth.json").read_text())
    spec = meta["spec"]
    for noise in spec["tracker"].values():
        if isinstance(noise, dict) and "enabled" in noise:
            noise["enabled"] = False
    spec["descriptions"]["outlier_rate"] = 0.0
    spec_path = out.parent / "clean_spec.yaml"
    spec_path.write_text(yaml.safe_dump(spec))
    sadgs("synth", "--spec", str(spec_path), "--seed", str(meta["seed"]), "--out", str(out), "--no-progress")
    return out


def prepare_run(geometry_run: Path, scene: Path, out: Path, runtime: list[str]) -> None:
    from sadgs.run_folder import RunFolder

    if out.exists():
        shutil.rmtree(out)
    shutil.copytree(geometry_run, out, ignore=shutil.ignore_patterns("priors", "semantic", "eval", "query", "cache"))
    # the clean scene has the noisy one's images and cameras: the copied geometry belongs to it as well
    RunFolder(out).set_data(scene)
    sadgs(
        "priors", str(scene), "--out", str(out), *runtime,
        "--priors.masks", f"import-gg:{scene / 'object_mask'}", "--priors.describer", f"file:{scene / 'descriptions.json'}",
    )


def score(run: Path, demo: Path, device: str, backend: str) -> dict:
    from sadgs.config import RuntimeConfig
    from sadgs.evaluation.protocols import get_protocol, read_protocol_labels, score_frames
    from sadgs.evaluation.run_eval import camera_at_size
    from sadgs.priors.formats import read_track_mask
    from sadgs.query.field import SemanticField
    from sadgs.run_folder import RunFolder
    from sadgs.runtime import start_runtime

    cfg = RunFolder(run).load_config()
    field = SemanticField.open(run, cfg, start_runtime(RuntimeConfig(device=device, backend=backend)))
    tracks = json.loads((demo / "ground_truth" / "tracks.json").read_text())
    objects = {o["object_id"]: o["query"] for o in tracks["objects"]}
    queries = sorted(set(objects.values()))
    folded = field.folded(queries)
    test = [c for c in field.cameras if c.split == "test"]
    maps: dict[str, dict[str, np.ndarray]] = {}
    ious = []
    for camera in test:
        rel = field.relevancy_maps(camera, folded).cpu().numpy()
        maps[camera.name] = dict(zip(queries, rel))
        gt = read_track_mask(demo / "ground_truth" / "ids" / f"{Path(camera.name).stem}.png")
        for object_id, query in objects.items():
            truth = gt == object_id
            if truth.any():
                pred = maps[camera.name][query] > field.cfg.query.relevancy_threshold
                ious.append(float((pred & truth).sum() / (pred | truth).sum()))
    protocol = get_protocol("lerf-ovs")
    label_dir = next((demo / "label").iterdir())
    frames = [f for f in read_protocol_labels(protocol, label_dir) if field.cameras[f.index].split == "test"]
    # the labels may be larger than the training images: render those frames at the label size, as `sadgs eval` does
    at_label_size = {}
    for frame in frames:
        camera = field.cameras[frame.index]
        if (frame.height, frame.width) == (camera.height, camera.width):
            at_label_size[frame.name] = maps[camera.name]
        else:
            sized = camera_at_size(camera, frame.height, frame.width)
            at_label_size[frame.name] = dict(zip(queries, field.relevancy_maps(sized, folded).cpu().numpy()))
    result = score_frames(protocol, frames, lambda f, q: at_label_size[f.name].get(q), progress=False)
    return {"quick_miou": float(np.mean(ious)), "lerf_ovs": result.summary()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("demo", type=Path)
    parser.add_argument("run", type=Path, help="run folder with the demo scene's complete geometry stage")
    parser.add_argument("out", type=Path)
    parser.add_argument("--device", default="cpu", help="--runtime.device: auto, cpu, cuda or cuda:N")
    parser.add_argument("--backend", default="cpu", choices=["auto", "torch", "cpu", "gsplat"],
                        help="--runtime.backend")
    parser.add_argument("--iterations", type=int, default=0, help="semantic iterations (0 = the demo preset's)")
    parser.add_argument("--variants", nargs="*", default=list(VARIANTS), choices=list(VARIANTS))
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    scenes = {"noisy": args.demo.resolve()}
    if any(VARIANTS[v][0] == "clean" for v in args.variants):
        scenes["clean"] = clean_scene(args.demo.resolve(), args.out.resolve() / "clean_scene")
    runtime = ["--runtime.device", args.device, "--runtime.backend", args.backend]
    results = {}
    for variant in args.variants:
        which, extra = VARIANTS[variant]
        run = args.out / variant
        prepare_run(args.run, scenes[which], run, runtime)
        cmd = ["semantic", str(run), *runtime, *extra]
        if args.iterations:
            cmd += ["--semantic.iterations", str(args.iterations)]
        start = time.time()
        sadgs(*cmd)
        seconds = time.time() - start
        metrics = json.loads((run / "semantic" / "metrics.json").read_text())
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            scores = score(run, scenes[which], args.device, args.backend)
        results[variant] = {
            "semantic_command_seconds": round(seconds, 1),
            "ms_per_iteration": metrics["ms_per_iteration"],
            "loss_first_tenth": metrics["loss_first_tenth"],
            "loss_last_tenth": metrics["loss_last_tenth"],
            "quick_miou": round(scores["quick_miou"], 4),
            "lerf_ovs_miou": scores["lerf_ovs"]["miou"],
            "lerf_ovs_localization": scores["lerf_ovs"]["localization_accuracy"],
            "gsfl_truth": metrics.get("gsfl_truth"),
            "gsfl_final_update_rate": metrics.get("gsfl_final_update_rate"),
            "gsfl_final_mean_consistency": metrics.get("gsfl_final_mean_consistency"),
        }
        print(json.dumps({variant: results[variant]}), file=sys.stderr)
    report = {"torch_threads": torch.get_num_threads(), "device": args.device, "backend": args.backend,
              "variants": results}
    (args.out / "semantic_demo.json").write_text(json.dumps(report, indent=2) + "\n")
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
