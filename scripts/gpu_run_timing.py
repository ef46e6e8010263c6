"""Time the stages of `sadgs run` on a real capture and print one JSON object.

The installed `sadgs` command runs as a user would run it: geometry (`--geometry-iterations`, default 3000),
priors from a tiny randomly initialised SAM2 checkpoint (the real SAM2 code path; no weights can be
downloaded) and a descriptions file written here, the semantic stage (`--semantic-iterations`, default
2000), one query and a LERF-OVS evaluation on labels written here. The figures are stage times (and the
geometry's PSNR, iterations per second, device and backend), not accuracy: the masks are random.

    python scripts/gpu_run_timing.py --data bird --out /tmp/bird_run            # CUDA, the paper preset
    python scripts/gpu_run_timing.py --data bird --out /tmp/r --device cpu --geometry-iterations 20 \
        --semantic-iterations 10 --downscale 8                                  # a CPU check of this script
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

PHRASES = ("a bird", "a branch", "a green leaf", "a wall", "the sky", "a feeder")
SAM2_FLAGS = ["--priors.sam2-image-size", "256", "--priors.points-per-side", "8", "--priors.pred-iou-thresh=-1000",
              "--priors.stability-score-thresh=-1000", "--priors.crop-n-layers", "0", "--priors.box-nms-thresh", "0.99"]
"""Random weights score low: keep every mask the generator proposes."""


def write_inputs(folder: Path, scene: Path, downscale: int) -> tuple[Path, Path, Path]:
    """A random SAM2 checkpoint, a descriptions file for track ids 1..64, LERF-OVS labels for two frames."""
    import torch
    from sam2.build_sam import build_sam2

    from sadgs.config import DataConfig
    from sadgs.evaluation.labels import label_object, write_lerf_label
    from sadgs.scene import load_scene

    folder.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(0)
    checkpoint = folder / "sam2.1_hiera_tiny.pt"
    torch.save({"model": build_sam2("configs/sam2.1/sam2.1_hiera_t.yaml", None, device="cpu").state_dict()}, checkpoint)
    cameras = load_scene(scene, DataConfig(downscale=downscale)).cameras
    train = [c.name for c in cameras if c.split == "train"]
    tracks = {str(k): [{"view": train[(k + j) % len(train)], "text": PHRASES[(k + j) % len(PHRASES)]} for j in range(3)]
              for k in range(1, 65)}
    descriptions = folder / "descriptions.json"
    descriptions.write_text(json.dumps({"format": "sadgs-descriptions/1", "tracks": tracks}))
    labels = folder / "labels"
    w, h = cameras[0].width, cameras[0].height
    for index in (1, 2):
        box = [w * 0.3, h * 0.3, w * 0.7, h * 0.7]
        polygon = [[box[0], box[1]], [box[2], box[1]], [box[2], box[3]], [box[0], box[3]]]
        write_lerf_label(labels / f"frame_{index:05d}.json", f"frame_{index:05d}.jpg", h, w, [label_object("bird", polygon, box)])
    return checkpoint, descriptions, labels


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=Path, required=True, help="capture folder (e.g. a copy of shared/data/bird)")
    parser.add_argument("--out", type=Path, required=True, help="run folder (created; must not exist)")
    parser.add_argument("--device", default="cuda", help="--runtime.device of the run")
    parser.add_argument("--downscale", type=int, default=2)
    parser.add_argument("--geometry-iterations", type=int, default=3000)
    parser.add_argument("--semantic-iterations", type=int, default=2000)
    args = parser.parse_args()
    if args.out.exists():
        parser.error(f"{args.out} exists: give a new run folder")
    checkpoint, descriptions, labels = write_inputs(args.out.with_name(args.out.name + "_inputs"), args.data, args.downscale)
    sadgs = Path(sys.executable).with_name("sadgs")
    command = [str(sadgs), "run", str(args.data), "--out", str(args.out), "--runtime.device", args.device,
               "--data.downscale", str(args.downscale), "--geometry.iterations", str(args.geometry_iterations),
               "--geometry.densify.refine-stop-iter", str(args.geometry_iterations // 2),
               "--semantic.iterations", str(args.semantic_iterations),
               "--priors.masks", f"sam2:{checkpoint}", *SAM2_FLAGS, "--priors.describer", f"file:{descriptions}",
               "--labels", str(labels), "--queries", "bird"]
    started = time.perf_counter()
    result = subprocess.run(command, capture_output=True, text=True)
    wall = time.perf_counter() - started
    if result.returncode != 0:
        print(result.stdout[-3000:] + result.stderr[-3000:], file=sys.stderr)
        return result.returncode
    manifest = json.loads((args.out / "manifest.json").read_text())
    geometry = json.loads((args.out / "geometry" / "metrics.json").read_text())
    semantic = json.loads((args.out / "semantic" / "metrics.json").read_text())
    table = {
        "data": str(args.data), "device": geometry.get("device"), "backend": geometry.get("backend"),
        "resolution": geometry.get("resolution"), "wall_s": round(wall, 1),
        "stage_s": {name: entry.get("seconds") for name, entry in manifest["stages"].items()},
        "geometry": {k: geometry.get(k) for k in ("iterations", "it_per_s", "n_gaussians", "psnr", "ssim")},
        "semantic": {"iterations": semantic.get("iterations"), "device": semantic.get("device"),
                     "backend": semantic.get("backend")},
    }
    print(json.dumps(table))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
