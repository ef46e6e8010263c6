"""A real user's path, typed as a user types it: the installed `sadgs` command in a subprocess, on the real
LLFF capture `fern` (20 photos, no masks), at 126×94 (a quarter of its 504×378 `images_8`) and a few iterations.

`sadgs run` gets SAM2 masks from a tiny randomly initialised SAM2 checkpoint (the real loading and tracking
code), a `file:` describer and a LERF-OVS labels folder, all written by the test; then `query`, `export` and
`eval` run on that run, and a rerun skips every complete stage. The rest is the bad-input sweep: each case
one test, each a one-line error naming the file or value, exit code 2, nothing unfinished marked complete.
"""

from __future__ import annotations

import json
import resource
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

pytest.importorskip("sam2")

pytestmark = pytest.mark.slow  # end-to-end runs: left out of the fast tier (-m "not slow")

SADGS = Path(sys.executable).with_name("sadgs")
DOWNSCALE = ["--data.downscale", "32"]  # of the full 4032×3024: fern ships images_8, resized to 126×94
SMALL = [
    "--preset", "demo", *DOWNSCALE,
    "--geometry.iterations", "40", "--geometry.densify.refine-start-iter", "10",
    "--geometry.densify.refine-every", "10", "--geometry.densify.refine-stop-iter", "30",
    "--semantic.iterations", "30",
]
"""A demo-preset run small enough for a test: 40 geometry and 30 semantic iterations at 126×94."""
SAM2_FLAGS = [
    "--priors.sam2-image-size", "128", "--priors.points-per-side", "4", "--priors.pred-iou-thresh=-1000",
    "--priors.stability-score-thresh=-1000", "--priors.crop-n-layers", "0", "--priors.box-nms-thresh", "0.99",
]
"""Random weights score low: accept every mask the generator proposes, at an eighth of SAM2's resolution."""
PHRASES = ["a green fern", "a fern leaf", "a brown wall", "a wooden table", "a dark pot", "a white wall"]
TRAIN_VIEWS = [f"image{i:03d}.png" for i in range(20) if i % 8]


def sadgs(*args: object, timeout: float = 600, **kwargs) -> subprocess.CompletedProcess:
    """The installed command, as a user runs it."""
    return subprocess.run([str(SADGS), *map(str, args)], capture_output=True, text=True, timeout=timeout, **kwargs)


def one_line_error(result: subprocess.CompletedProcess, *fragments: str) -> str:
    """Exit 2 and a single `sadgs: error: ...` line on stderr that contains every fragment."""
    assert result.returncode == 2, (result.returncode, result.stdout[-2000:], result.stderr[-3000:])
    errors = [line for line in result.stderr.splitlines() if line.startswith("sadgs: error:")]
    assert len(errors) == 1, result.stderr[-3000:]
    assert "Traceback" not in result.stderr, result.stderr[-3000:]
    for fragment in fragments:
        assert fragment in errors[0], errors[0]
    return errors[0]


def manifest(run: Path) -> dict:
    return json.loads((run / "manifest.json").read_text())


def stage_status(run: Path, stage: str) -> str | None:
    if not (run / "manifest.json").is_file():
        return None
    return manifest(run).get("stages", {}).get(stage, {}).get("status")


@pytest.fixture(scope="module")
def fern(shared_data: Path) -> Path:
    return shared_data / "fern"


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> dict[str, Path]:
    """What a user brings besides the capture: a SAM2 checkpoint, a descriptions file, LERF-OVS labels."""
    import torch
    from sam2.build_sam import build_sam2

    from sadgs.evaluation.labels import label_object, write_lerf_label

    root = tmp_path_factory.mktemp("inputs")
    torch.manual_seed(0)
    checkpoint = root / "sam2.1_hiera_tiny.pt"  # the release file name: its config is inferred from it
    torch.save({"model": build_sam2("configs/sam2.1/sam2.1_hiera_t.yaml", None, device="cpu").state_dict()}, checkpoint)
    tracks = {str(k): [{"view": TRAIN_VIEWS[(k + j) % len(TRAIN_VIEWS)], "text": PHRASES[(k + j) % len(PHRASES)]}
                       for j in range(3)] for k in range(1, 65)}
    descriptions = root / "descriptions.json"
    descriptions.write_text(json.dumps({"format": "sadgs-descriptions/1", "tracks": tracks}))
    labels = root / "labels"
    for frame in (1, 2, 9, 17):
        objects = [label_object("fern", [[60, 40], [200, 40], [200, 150], [60, 150]], [60, 40, 200, 150]),
                   label_object("wall", [[0, 0], [252, 0], [252, 30], [0, 30]], [0, 0, 252, 30])]
        write_lerf_label(labels / f"frame_{frame:05d}.json", f"frame_{frame:05d}.jpg", 189, 252, objects)
    return {"checkpoint": checkpoint, "descriptions": descriptions, "labels": labels, "root": root}


def priors_flags(inputs: dict[str, Path]) -> list[str]:
    return ["--priors.masks", f"sam2:{inputs['checkpoint']}", *SAM2_FLAGS,
            "--priors.describer", f"file:{inputs['descriptions']}"]


@pytest.fixture(scope="module")
def fern_run(fern: Path, inputs: dict[str, Path], tmp_path_factory) -> tuple[Path, subprocess.CompletedProcess]:
    """`sadgs run` on fern with every stage: geometry, SAM2 priors, semantic, a query and LERF-OVS eval."""
    run = tmp_path_factory.mktemp("fern") / "run"
    result = sadgs("run", fern, "--out", run, *SMALL, *priors_flags(inputs), "--labels", inputs["labels"],
                   "--queries", "fern")
    assert result.returncode == 0, result.stderr[-4000:]
    return run, result


@pytest.fixture
def run_copy(fern_run, tmp_path) -> Path:
    """A copy of the finished run that a test may damage."""
    copy = tmp_path / "run"
    shutil.copytree(fern_run[0], copy)
    return copy


# ---- the user path ------------------------------------------------------------------------------------


@pytest.mark.shared
def test_run_makes_every_stage_and_a_report(fern_run):
    run, result = fern_run
    stages = manifest(run)["stages"]
    assert [s for s in ("geometry", "priors", "semantic", "query", "eval-lerf-ovs") if stages[s]["status"] == "complete"] == [
        "geometry", "priors", "semantic", "query", "eval-lerf-ovs"]
    config = json.loads((run / "config.json").read_text())
    assert config["preset"] == "demo" and config["run_format"] >= 2
    assert config["priors"]["masks"].startswith("sam2:") and config["priors"]["describer"].startswith("file:")
    assert config["decoding"]["temperature"] == 1.0  # the demo preset's T, recorded
    report = json.loads((run / "report.json").read_text())
    assert report["semantic"]["miou"] is not None and report["geometry"]["psnr"] is not None
    assert "device cpu" in result.stdout


@pytest.mark.shared
def test_query_uses_the_runs_temperature_and_threshold(fern_run):
    run, _ = fern_run
    result = sadgs("query", run, "--queries", "fern", "--views", "image000.png")
    assert result.returncode == 0, result.stderr[-3000:]
    summary = json.loads((run / "query" / "fern" / "query.json").read_text())
    assert summary["temperature"] == 1.0 and summary["relevancy_threshold"] == 0.6
    assert (run / "query" / "fern" / "image000_overlay.png").is_file()
    assert "overriding" not in result.stdout


@pytest.mark.shared
def test_export_override_is_reported_and_recorded(run_copy, tmp_path):
    out = tmp_path / "fern.ply"
    result = sadgs("export", run_copy, "--queries", "fern", "--out", out, "--query.relevancy-threshold", "0.3",
                   "--query.extract-masks", "threshold")
    assert result.returncode == 0, result.stderr[-3000:]
    assert "query.relevancy_threshold 0.6 → 0.3" in result.stdout and "masks: relevancy > 0.300" in result.stdout
    assert manifest(run_copy)["overrides"][-1]["changes"] == ["query.extract_masks scene → threshold",
                                                              "query.relevancy_threshold 0.6 → 0.3"]
    from sadgs.gaussians.ply import load_ply

    assert len(load_ply(out)) > 0


@pytest.mark.shared
def test_eval_reproduces_the_runs_report_exactly(run_copy, inputs):
    before = json.loads((run_copy / "report.json").read_text())
    for flags in (["--labels", inputs["labels"]], []):  # the labels the run recorded are the default
        result = sadgs("eval", run_copy, *flags)
        assert result.returncode == 0, result.stderr[-3000:]
        assert "overriding" not in result.stdout
        after = json.loads((run_copy / "report.json").read_text())
        assert after["semantic"]["miou"] == before["semantic"]["miou"]
        assert after["semantic"]["loc_acc"] == before["semantic"]["loc_acc"]
        assert after["eval"] == before["eval"]


@pytest.mark.shared
def test_rerun_skips_every_complete_stage(fern_run, fern, inputs):
    run, _ = fern_run
    started = time.perf_counter()
    result = sadgs("run", fern, "--out", run, *SMALL, *priors_flags(inputs), "--labels", inputs["labels"],
                   "--queries", "fern")
    assert result.returncode == 0, result.stderr[-3000:]
    assert result.stdout.count("complete, skipped") == 5, result.stdout
    assert time.perf_counter() - started < 120


# ---- bad input, through the CLI ------------------------------------------------------------------------


@pytest.mark.shared
def test_no_priors_flags_on_a_capture_without_masks_says_what_to_pass(fern, tmp_path):
    run = tmp_path / "run"
    error = one_line_error(sadgs("run", fern, "--out", run, *SMALL), "--priors.masks")
    assert "fern" in error
    assert stage_status(run, "geometry") is None  # it failed before geometry started


@pytest.mark.shared
def test_missing_sam2_checkpoint_fails_before_geometry(fern, inputs, tmp_path):
    run = tmp_path / "run"
    missing = tmp_path / "sam2.1_hiera_tiny.pt"
    result = sadgs("run", fern, "--out", run, *SMALL, "--priors.masks", f"sam2:{missing}", *SAM2_FLAGS,
                   "--priors.describer", f"file:{inputs['descriptions']}")
    one_line_error(result, str(missing))
    assert stage_status(run, "geometry") is None


@pytest.mark.shared
def test_truncated_sam2_checkpoint_is_one_line(fern, inputs, tmp_path):
    truncated = tmp_path / "sam2.1_hiera_tiny.pt"
    truncated.write_bytes(inputs["checkpoint"].read_bytes()[:4096])
    result = sadgs("run", fern, "--out", tmp_path / "run", *SMALL, "--priors.masks", f"sam2:{truncated}",
                   *SAM2_FLAGS, "--priors.describer", f"file:{inputs['descriptions']}")
    one_line_error(result, str(truncated))
    assert stage_status(tmp_path / "run", "geometry") is None


@pytest.mark.shared
def test_corrupt_descriptions_file_is_one_line(fern, inputs, tmp_path):
    broken = tmp_path / "descriptions.json"
    broken.write_text('{"format": "sadgs-descriptions/1", "tracks": {"1": [')
    result = sadgs("run", fern, "--out", tmp_path / "run", *SMALL, "--priors.masks", f"sam2:{inputs['checkpoint']}",
                   *SAM2_FLAGS, "--priors.describer", f"file:{broken}")
    one_line_error(result, str(broken))


def _write_masks(folder: Path, size: tuple[int, int], ids: tuple[int, int] = (1, 2)) -> Path:
    """Gaussian Grouping-style 8-bit masks for fern's 20 images: two rectangles."""
    folder.mkdir(parents=True)
    width, height = size
    for i in range(20):
        mask = np.zeros((height, width), np.uint8)
        mask[height // 4 : height // 2, width // 4 : width // 2] = ids[0]
        mask[height // 2 :, width // 2 :] = ids[1]
        Image.fromarray(mask).save(folder / f"image{i:03d}.png")
    return folder


@pytest.mark.shared
def test_descriptions_naming_unknown_track_ids(fern, tmp_path):
    masks = _write_masks(tmp_path / "masks", (126, 94))
    descriptions = tmp_path / "descriptions.json"
    descriptions.write_text(json.dumps({"format": "sadgs-descriptions/1",
                                        "tracks": {"7": [{"view": "image001.png", "text": "a fern"}]}}))
    result = sadgs("run", fern, "--out", tmp_path / "run", *SMALL, "--priors.masks", f"import-gg:{masks}",
                   "--priors.describer", f"file:{descriptions}")
    one_line_error(result, str(descriptions), "7")
    assert stage_status(tmp_path / "run", "geometry") is None


@pytest.mark.shared
def test_masks_of_another_aspect_ratio(fern, tmp_path):
    masks = _write_masks(tmp_path / "masks", (100, 100))
    descriptions = tmp_path / "descriptions.json"
    descriptions.write_text(json.dumps({"format": "sadgs-descriptions/1",
                                        "tracks": {"1": [{"view": "image001.png", "text": "a fern"}]}}))
    result = sadgs("run", fern, "--out", tmp_path / "run", *SMALL, "--priors.masks", f"import-gg:{masks}",
                   "--priors.describer", f"file:{descriptions}")
    one_line_error(result, "aspect")
    assert stage_status(tmp_path / "run", "geometry") is None


@pytest.mark.shared
def test_truncated_ply_to_import(fern, inputs, tmp_path):
    ply = tmp_path / "point_cloud.ply"
    ply.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 1000\nproperty float x\nend_header\n\x00\x01")
    result = sadgs("run", fern, "--out", tmp_path / "run", *SMALL, *priors_flags(inputs), "--geometry.from-ply", ply)
    one_line_error(result, str(ply))
    assert stage_status(tmp_path / "run", "geometry") is None


@pytest.mark.shared
def test_truncated_safetensors_head(run_copy):
    head = run_copy / "semantic" / "head.safetensors"
    head.write_bytes(head.read_bytes()[:100])
    one_line_error(sadgs("query", run_copy, "--queries", "fern"), "head.safetensors")


@pytest.mark.shared
def test_run_folder_of_another_sadgs_version(run_copy, inputs):
    config = json.loads((run_copy / "config.json").read_text())
    config["run_format"], config["sadgs_version"] = 1, "0.0.9"
    (run_copy / "config.json").write_text(json.dumps(config))
    one_line_error(sadgs("eval", run_copy, "--labels", inputs["labels"]), "config.json", "0.0.9")


@pytest.mark.shared
@pytest.mark.parametrize("command", ["geometry", "points"])
def test_run_folder_of_another_scene(run_copy, shared_data, command):
    one_line_error(sadgs(command, shared_data / "bird", "--out", run_copy), "this run was made from", "fern")
    assert not (run_copy / "points").exists()


@pytest.mark.shared
def test_labels_missing_keys(run_copy, tmp_path):
    labels = tmp_path / "labels"
    labels.mkdir()
    (labels / "frame_00001.json").write_text(json.dumps({"info": {"name": "frame_00001.jpg"}, "objects": [{"category": "fern"}]}))
    one_line_error(sadgs("eval", run_copy, "--labels", labels), "frame_00001.json")


@pytest.mark.shared
def test_labels_naming_an_unknown_frame(fern, inputs, tmp_path):
    from sadgs.evaluation.labels import label_object, write_lerf_label

    labels = tmp_path / "labels"
    write_lerf_label(labels / "frame_00099.json", "frame_00099.jpg", 189, 252,
                     [label_object("fern", [[1, 1], [9, 1], [9, 9]], [1, 1, 9, 9])])
    result = sadgs("run", fern, "--out", tmp_path / "run", *SMALL, *priors_flags(inputs), "--labels", labels)
    one_line_error(result, "frame_00099")
    assert stage_status(tmp_path / "run", "geometry") is None


@pytest.mark.shared
@pytest.mark.parametrize("text", ["", "   ", "x" * 10_000])
def test_empty_or_huge_query(fern_run, text):
    one_line_error(sadgs("query", fern_run[0], "--queries", text), "query")


@pytest.mark.shared
def test_query_on_an_unfinished_semantic_stage(run_copy):
    data = manifest(run_copy)
    data["stages"]["semantic"]["status"] = "interrupted"
    (run_copy / "manifest.json").write_text(json.dumps(data))
    one_line_error(sadgs("query", run_copy, "--queries", "fern"), "semantic", "interrupted")


def _interrupt_when(command: list[object], ready, timeout: float = 300) -> subprocess.CompletedProcess:
    """Start the command, send Ctrl-C (SIGINT) once `ready()` holds, return how it ended. `ready` must name a
    point with work still left that the command cannot finish on its own (a request it waits on, a loop far
    longer than the test), so the verdict does not depend on the machine's speed."""
    process = subprocess.Popen([str(SADGS), *map(str, command)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + timeout
    while not ready() and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)
    if process.poll() is not None or not ready():
        process.kill()
        stdout, stderr = process.communicate()
        raise AssertionError(f"the command did not reach the point to interrupt: {stderr[-2000:]}")
    for _ in range(5):  # as a user does: Python drops an interrupt that lands in an object's __del__
        process.send_signal(signal.SIGINT)
        try:
            stdout, stderr = process.communicate(timeout=5)
            break
        except subprocess.TimeoutExpired:
            continue
    else:
        stdout, stderr = process.communicate(timeout=120)
    return subprocess.CompletedProcess(process.args, process.returncode, stdout, stderr)


class HeldVLM:
    """An OpenAI-compatible VLM on the loopback that holds its first chat request until `release()`: while it
    waits, the priors stage is running with its descriptions still to come."""

    def __init__(self) -> None:
        import threading
        from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

        self.asked, self.released = threading.Event(), threading.Event()
        vlm = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def _json(self, payload: dict) -> None:
                data = json.dumps(payload).encode()
                self.send_response(200)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            def do_GET(self):
                self._json({"object": "list", "data": [{"id": "m", "object": "model"}]})

            def do_POST(self):
                self.rfile.read(int(self.headers["Content-Length"]))
                vlm.asked.set()
                vlm.released.wait(timeout=300)
                self._json({"choices": [{"message": {"role": "assistant", "content": "a green fern"}}]})

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    def __enter__(self) -> "HeldVLM":
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.released.set()
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.mark.shared
def test_ctrl_c_during_priors_then_rerun_continues(run_copy, fern, inputs):
    """Ctrl-C while the priors stage waits for the VLM's first answer (its masks tracked, every description
    still to come); the rerun, with the VLM answering, completes the stage."""
    with HeldVLM() as vlm:
        command = ["priors", fern, "--out", run_copy, "--priors.masks", f"sam2:{inputs['checkpoint']}", *SAM2_FLAGS,
                   "--priors.describer", f"openai:{vlm.url}", "--priors.vlm-model", "m", "--priors.views-per-track", "1"]
        result = _interrupt_when(command, vlm.asked.is_set)
        assert result.returncode == 130, result.stderr[-3000:]
        assert stage_status(run_copy, "priors") == "interrupted"
        vlm.released.set()
        again = sadgs(*command)
    assert again.returncode == 0, again.stderr[-3000:]
    assert stage_status(run_copy, "priors") == "complete"
    assert stage_status(run_copy, "geometry") == "complete"


@pytest.mark.shared
def test_ctrl_c_during_eval_then_rerun_completes(run_copy, tmp_path):
    """Ctrl-C once the evaluation stage runs a decoding sweep over 2000 temperatures (far more work than the
    test waits for); the rerun without the sweep completes."""
    from sadgs.evaluation.labels import label_object, write_lerf_label

    labels = tmp_path / "labels"
    for frame in range(1, 6):
        write_lerf_label(labels / f"frame_{frame:05d}.json", f"frame_{frame:05d}.jpg", 756, 1008,
                         [label_object("fern", [[100, 100], [900, 100], [900, 700]], [100, 100, 900, 700])])
    temperatures = [f"{t:.5f}" for t in np.geomspace(0.01, 10.0, 2000)]
    result = _interrupt_when(["eval", run_copy, "--labels", labels, "--sweep", "--sweep-grid.temperatures", *temperatures],
                             lambda: stage_status(run_copy, "eval-lerf-ovs") == "running")
    assert result.returncode == 130, result.stderr[-3000:]
    assert stage_status(run_copy, "eval-lerf-ovs") == "interrupted"
    again = sadgs("eval", run_copy, "--labels", labels)
    assert again.returncode == 0, again.stderr[-3000:]
    assert stage_status(run_copy, "eval-lerf-ovs") == "complete"


@pytest.mark.shared
def test_full_disk_while_writing_leaves_nothing_half_written(run_copy):
    """The file-size limit makes every write past 16 KiB fail (EFBIG), as a full disk would (ENOSPC): the
    query's 126×94 float32 map (47 KiB) cannot be written."""
    shutil.rmtree(run_copy / "query")

    def small_files() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (16 * 1024, 16 * 1024))

    result = subprocess.run([str(SADGS), "query", str(run_copy), "--queries", "fern", "--views", "image000.png"],
                            capture_output=True, text=True, timeout=300, preexec_fn=small_files)
    one_line_error(result, "could not be written", "image000_relevancy.npy")
    leftovers = [p for p in (run_copy / "query").rglob("*") if p.name.endswith(".tmp") or ".tmp." in p.name]
    assert not leftovers
    assert not (run_copy / "query" / "fern" / "query.json").exists()


@pytest.mark.shared
def test_run_from_an_existing_splat_imports_it_as_the_geometry(fern_run, fern, inputs, tmp_path):
    """A user's trained splat (here the fern run's own, rewritten by plyfile in gsplat's exporter order)."""
    from plyfile import PlyData, PlyElement

    source = PlyData.read(str(fern_run[0] / "geometry" / "point_cloud.ply"))["vertex"].data
    names = [n for n in source.dtype.names if n not in ("nx", "ny", "nz")]
    splat = np.empty(len(source), dtype=[(n, "<f4") for n in names])
    for name in names:
        splat[name] = source[name]
    ply = tmp_path / "splat.ply"
    PlyData([PlyElement.describe(splat, "vertex")]).write(str(ply))
    masks = _write_masks(tmp_path / "masks", (126, 94))
    descriptions = tmp_path / "descriptions.json"
    descriptions.write_text(json.dumps({"format": "sadgs-descriptions/1", "tracks": {
        "1": [{"view": "image001.png", "text": "a fern"}], "2": [{"view": "image002.png", "text": "a wall"}]}}))
    run = tmp_path / "run"
    result = sadgs("run", fern, "--out", run, *SMALL, "--priors.masks", f"import-gg:{masks}",
                   "--priors.describer", f"file:{descriptions}", "--geometry.from-ply", ply)
    assert result.returncode == 0, result.stderr[-3000:]
    metrics = json.loads((run / "geometry" / "metrics.json").read_text())
    assert metrics["imported_from"]["path"] == str(ply.resolve())
    trained = json.loads((fern_run[0] / "geometry" / "metrics.json").read_text())
    assert metrics["psnr"] == pytest.approx(trained["psnr"], abs=0.05)
    assert not (run / "geometry" / "checkpoint.pt").exists()
    assert stage_status(run, "semantic") == "complete"
