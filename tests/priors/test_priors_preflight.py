"""`preflight_priors`: every bad input the priors stage can see before it starts is one line naming the file
or value and the fix; good input comes back resolved (absolute paths, the SAM2 config named). All through
the real checks, on small captures, tiny random checkpoints and servers on 127.0.0.1."""

from __future__ import annotations

import json
import shutil
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np
import pytest
from PIL import Image
from priors_scenes import BOXES, free_port, small_capture
from tiny_models import TINY_SAM2_CONFIG

from sadgs.config import DataConfig, PriorsConfig, TextEncoderConfig
from sadgs.errors import SadgsError
from sadgs.priors.formats import write_descriptions
from sadgs.priors.preflight import preflight_priors, resolve_specs
from sadgs.scene import load_scene

torch = pytest.importorskip("torch")


def describe(path: Path, ids) -> Path:
    write_descriptions(path, {i: [{"view": "001.png", "text": f"object {i}"}] for i in ids})
    return path


@pytest.fixture()
def capture(tmp_path) -> Path:
    """Six 32×24 views (000 held out), object_mask/ with ids 3 and 8, descriptions.json for both."""
    root = small_capture(tmp_path / "capture")
    describe(root / "descriptions.json", BOXES)
    return root


def preflight(root: Path, text_encoder: str = "minilm", **priors) -> PriorsConfig:
    return preflight_priors(PriorsConfig(**priors), load_scene(root, DataConfig()), TextEncoderConfig(name=text_encoder))


def refused(root: Path, *fragments: str, **priors) -> str:
    """The one-line error of a preflight that must fail; each fragment must be in it."""
    with pytest.raises(SadgsError) as err:
        preflight(root, **priors)
    message = str(err.value)
    assert "\n" not in message
    for fragment in fragments:
        assert fragment in message
    return message


# ---- specs --------------------------------------------------------------------------------------------


def test_auto_specs_take_the_captures_object_mask_and_descriptions(capture):
    resolved = preflight(capture)
    assert resolved.masks == f"import-gg:{capture.resolve() / 'object_mask'}"
    assert resolved.describer == f"file:{capture.resolve() / 'descriptions.json'}"


def test_auto_masks_fall_back_to_deva_annotations(tmp_path):
    root = small_capture(tmp_path / "capture")
    shutil.rmtree(root / "object_mask")
    (root / "Annotations").mkdir()
    long_ids = {70000: (0.1, 0.1, 0.5, 0.6), 70001: (0.6, 0.5, 0.9, 0.9)}
    for i in range(6):
        rgb = np.zeros((24, 32, 3), dtype=np.uint8)
        for track_id, (x0, y0, x1, y1) in long_ids.items():
            rgb[int(y0 * 24) : int(y1 * 24), int(x0 * 32) : int(x1 * 32)] = [track_id % 256, track_id // 256 % 256, track_id // 65536]
        Image.fromarray(rgb).save(root / "Annotations" / f"{i:03d}.png")
    describe(root / "descriptions.json", long_ids)  # keyed by DEVA's ids
    assert preflight(root).masks == f"import-deva:{root.resolve() / 'Annotations'}"
    describe(root / "descriptions.json", [1, 2])  # keyed by the 1..K sadgs renumbers them to
    preflight(root)
    describe(root / "descriptions.json", [1, 3])
    refused(root, "describes track ids [3]")


def test_auto_masks_without_tracks_in_the_capture_say_what_to_pass(capture):
    shutil.rmtree(capture / "object_mask")
    refused(capture, f"{capture.resolve()}: no tracked masks in the capture (object_mask/ or Annotations/)",
            "--priors.masks sam2:<checkpoint.pt>", "import-deva:<dir> / import-gg:<dir>")


def test_auto_describer_without_descriptions_json_says_what_to_pass(capture):
    (capture / "descriptions.json").unlink()
    refused(capture, f"{capture.resolve()}: no descriptions.json in the capture",
            "--priors.describer qwen3-vl:<model dir> | openai:<base url> | file:<descriptions.json>")


def test_bare_specs_are_the_captures_folders(capture):
    resolved = resolve_specs(PriorsConfig(masks="import-deva", describer="file"), capture)
    assert resolved.masks == f"import-deva:{capture.resolve() / 'Annotations'}"
    assert resolved.describer == f"file:{capture.resolve() / 'descriptions.json'}"
    assert preflight(capture, masks="import-gg", describer="file").masks == f"import-gg:{capture.resolve() / 'object_mask'}"


def test_full_specs_with_relative_paths_are_recorded_absolute(capture, tmp_path, monkeypatch):
    masks = tmp_path / "elsewhere" / "masks"
    shutil.copytree(capture / "object_mask", masks)
    describe(tmp_path / "elsewhere" / "hand.json", [3])
    monkeypatch.chdir(tmp_path / "elsewhere")
    resolved = preflight(capture, masks="import-gg:masks", describer="file:hand.json")
    assert resolved.masks == f"import-gg:{masks.resolve()}"
    assert resolved.describer == f"file:{(tmp_path / 'elsewhere' / 'hand.json').resolve()}"


@pytest.mark.parametrize("spec, fragment", [("sam2", "SAM2 needs its checkpoint file: sam2:<checkpoint.pt>"),
                                            ("sam", "SAM needs its checkpoint file: sam:<")])
def test_bare_sam_specs_ask_for_a_checkpoint(capture, spec, fragment):
    refused(capture, f"--priors.masks {spec!r}", fragment, masks=spec)


def test_unknown_mask_spec(capture):
    refused(capture, "--priors.masks 'sam3:/m.pt'", "expected sam2:<checkpoint>", masks="sam3:/m.pt")


@pytest.mark.parametrize("spec, fragment", [("llava:/m", "expected qwen3-vl:<path>"),
                                            ("openai:localhost:8000/v1", "starts with http:// or https://")])
def test_bad_describer_spec(capture, spec, fragment):
    refused(capture, f"--priors.describer {spec!r}", fragment, describer=spec)


def test_sam2_image_size_not_a_multiple_of_64(capture):
    refused(capture, "--priors.sam2-image-size 100", "multiple of 64", sam2_image_size=100)


def test_video_checkpoint_without_sam_masks(capture, tiny_sam2_checkpoint):
    refused(capture, "--priors.video-checkpoint", "only sam: masks", "drop the flag", video_checkpoint=str(tiny_sam2_checkpoint))


# ---- checkpoints --------------------------------------------------------------------------------------


def test_sam2_spec_is_resolved_with_the_config_its_file_name_implies(capture, tiny_sam2_checkpoint):
    start = time.perf_counter()
    resolved = preflight(capture, masks=f"sam2:{tiny_sam2_checkpoint}")
    assert time.perf_counter() - start < 5.0  # memory-mapped: no tensor is read
    assert resolved.masks == f"sam2:{tiny_sam2_checkpoint.resolve()},{TINY_SAM2_CONFIG}"


def test_missing_sam2_checkpoint(capture, tmp_path):
    refused(capture, f"{tmp_path / 'sam2.1_hiera_large.pt'}: SAM2 checkpoint not found", "download e.g. sam2.1_hiera_large.pt",
            masks=f"sam2:{tmp_path / 'sam2.1_hiera_large.pt'}")


@pytest.mark.parametrize("damage", ["truncated", "garbage", "empty"])
def test_corrupt_sam2_checkpoint(capture, tiny_sam2_checkpoint, tmp_path, damage):
    data = tiny_sam2_checkpoint.read_bytes()
    bad = tmp_path / "sam2.1_hiera_tiny.pt"
    bad.write_bytes({"truncated": data[: len(data) // 2], "garbage": b"not a checkpoint" * 100, "empty": b""}[damage])
    refused(capture, f"{bad}: not a readable SAM2 checkpoint", "corrupt or truncated: download it again", masks=f"sam2:{bad}")


def test_a_torch_file_that_is_not_a_sam2_checkpoint(capture, tmp_path):
    other = tmp_path / "sam2.1_hiera_tiny.pt"
    torch.save({"state_dict": {"w": torch.zeros(2)}}, other)
    refused(capture, f"{other}: not a SAM2 checkpoint", masks=f"sam2:{other}")


def test_sam2_checkpoint_whose_name_implies_no_config(capture, tiny_sam2_checkpoint, tmp_path):
    renamed = tmp_path / "my_sam2.pt"
    shutil.copy(tiny_sam2_checkpoint, renamed)
    refused(capture, f"{renamed}: cannot tell which SAM2 config", "sam2:<checkpoint>,configs/sam2.1/sam2.1_hiera_l.yaml",
            masks=f"sam2:{renamed}")
    assert preflight(capture, masks=f"sam2:{renamed},{TINY_SAM2_CONFIG}").masks.endswith(f",{TINY_SAM2_CONFIG}")


def test_sam2_config_the_installed_sam2_does_not_ship(capture, tiny_sam2_checkpoint):
    refused(capture, "configs/nope.yaml: not a SAM2 config of the installed sam2", masks=f"sam2:{tiny_sam2_checkpoint},configs/nope.yaml")


def test_sam2_checkpoint_for_another_config(capture, tiny_sam2_checkpoint):
    refused(capture, f"{tiny_sam2_checkpoint}: does not match SAM2 config configs/sam2.1/sam2.1_hiera_s.yaml",
            "checkpoint: 96-d, 12 blocks; config: 96-d, 16 blocks",
            masks=f"sam2:{tiny_sam2_checkpoint},configs/sam2.1/sam2.1_hiera_s.yaml")
    refused(capture, "checkpoint: 96-d, 12 blocks; config: 144-d, 48 blocks",
            masks=f"sam2:{tiny_sam2_checkpoint},configs/sam2.1/sam2.1_hiera_l.yaml")


def test_sam_checkpoint_and_its_video_predictor_are_resolved(capture, vit_b_sam_checkpoint, tiny_sam2_checkpoint):
    resolved = preflight(capture, masks=f"sam:{vit_b_sam_checkpoint}", video_checkpoint=str(tiny_sam2_checkpoint))
    assert resolved.masks == f"sam:{vit_b_sam_checkpoint.resolve()}"
    assert resolved.video_checkpoint == f"{tiny_sam2_checkpoint.resolve()},{TINY_SAM2_CONFIG}"


def test_missing_video_checkpoint_of_sam(capture, vit_b_sam_checkpoint, tmp_path):
    refused(capture, f"{tmp_path / 'sam2.1_hiera_tiny.pt'}: SAM2 checkpoint not found",
            masks=f"sam:{vit_b_sam_checkpoint}", video_checkpoint=str(tmp_path / "sam2.1_hiera_tiny.pt"))


def test_sam_checkpoint_of_another_architecture(capture, vit_b_sam_checkpoint, tmp_path):
    renamed = tmp_path / "sam_vit_h_4b8939.pth"
    shutil.copy(vit_b_sam_checkpoint, renamed)
    refused(capture, f"{renamed}: holds a 768-d image encoder, not SAM vit_h (1280-d)", masks=f"sam:{renamed}")


def test_truncated_sam_checkpoint(capture, vit_b_sam_checkpoint, tmp_path):
    bad = tmp_path / "sam_vit_b_01ec64.pth"
    bad.write_bytes(vit_b_sam_checkpoint.read_bytes()[:100_000])
    refused(capture, f"{bad}: not a readable SAM checkpoint", masks=f"sam:{bad}")


# ---- imported masks -----------------------------------------------------------------------------------


def test_missing_mask_folder(capture, tmp_path):
    refused(capture, f"{tmp_path / 'nope'}: mask folder not found", masks=f"import-gg:{tmp_path / 'nope'}")


def test_a_training_image_without_a_mask_names_the_first_missing(capture):
    (capture / "object_mask" / "002.png").unlink()
    (capture / "object_mask" / "004.png").unlink()
    refused(capture, f"{capture.resolve() / 'object_mask' / '002.png'}: no tracked mask for training image 002.png (2 of 5 have none)")


def test_a_held_out_view_without_a_mask_is_fine(capture):
    (capture / "object_mask" / "000.png").unlink()  # every 8th view, from the first, is held out
    preflight(capture)


def test_corrupt_mask_png(capture):
    mask = capture / "object_mask" / "003.png"
    mask.write_bytes(mask.read_bytes()[:40])
    refused(capture, f"{mask.resolve()}: corrupt mask PNG")


def test_masks_of_another_aspect_ratio(capture):
    mask = capture / "object_mask" / "003.png"
    Image.fromarray(np.zeros((24, 24), dtype=np.uint8)).save(mask)
    refused(capture, f"{mask.resolve()}: mask size 24×24 matches no image size (the image is 32×24")


def test_masks_of_the_same_aspect_ratio_at_another_size_pass(capture):
    for mask in (capture / "object_mask").iterdir():
        with Image.open(mask) as img:
            img.resize((64, 48), Image.NEAREST).save(mask)
    preflight(capture)  # resized at run time, with a warning


# ---- descriptions file --------------------------------------------------------------------------------


def test_descriptions_file_not_found(capture, tmp_path):
    refused(capture, f"{tmp_path / 'd.json'}: file not found", describer=f"file:{tmp_path / 'd.json'}")


def test_descriptions_file_that_is_not_json(capture):
    (capture / "descriptions.json").write_text('{"format": "sadgs-descriptions/1", "tracks": {')
    refused(capture, f"{capture.resolve() / 'descriptions.json'}: not valid JSON")


def test_descriptions_file_of_another_format(capture):
    (capture / "descriptions.json").write_text(json.dumps({"format": "labels/2", "tracks": {}}))
    refused(capture, "format 'labels/2' is not 'sadgs-descriptions/1'", 'add "format": "sadgs-descriptions/1"')
    (capture / "descriptions.json").write_text(json.dumps({"frames": []}))
    refused(capture, "not a descriptions file")


def test_descriptions_naming_track_ids_the_masks_do_not_contain(capture):
    describe(capture / "descriptions.json", [3, 8, 41, 42])
    refused(capture, f"{capture.resolve() / 'descriptions.json'}: describes track ids [41, 42] that the masks in "
            f"{capture.resolve() / 'object_mask'} do not contain", "key the file by the masks' ids")


def test_descriptions_of_a_track_seen_only_in_a_held_out_view_pass(capture):
    held_out = capture / "object_mask" / "000.png"
    ids = np.asarray(Image.open(held_out)).copy()
    ids[0:2, 0:2] = 5
    Image.fromarray(ids).save(held_out)
    describe(capture / "descriptions.json", [3, 5, 8])
    preflight(capture)  # the stage skips track 5 with a warning: it has no training view


# ---- VLM backends -------------------------------------------------------------------------------------


def tiny_qwen_folder(path: Path, config: str | None) -> Path:
    path.mkdir(parents=True, exist_ok=True)
    if config is not None:
        (path / "config.json").write_text(config)
    return path


@pytest.mark.parametrize(
    "config, weights, fragment",
    [
        (None, True, "no Qwen3-VL weights here (config.json missing)"),
        ('{"model_type": "qwen3_vl"', True, "config.json: not valid JSON"),
        ('{"model_type": "llama"}', True, "model_type 'llama' is not a Qwen3-VL model"),
        ('{"model_type": "qwen3_vl"}', False, "no *.safetensors weights next to config.json"),
    ],
    ids=["no-config", "config-not-json", "another-model", "no-weights"],
)
def test_bad_qwen3_vl_folder(capture, tmp_path, config, weights, fragment):
    folder = tiny_qwen_folder(tmp_path / "qwen", config)
    if weights:
        (folder / "model.safetensors").write_bytes(b"")
    refused(capture, fragment, describer=f"qwen3-vl:{folder}")


def test_qwen3_vl_folder_is_resolved(capture, tmp_path):
    folder = tiny_qwen_folder(tmp_path / "qwen", '{"model_type": "qwen3_vl"}')
    (folder / "model.safetensors").write_bytes(b"")
    assert preflight(capture, describer=f"qwen3-vl:{folder}").describer == f"qwen3-vl:{folder.resolve()}"


class ModelsServer:
    """A tiny OpenAI-compatible endpoint on 127.0.0.1 that answers GET /v1/models (and 404 elsewhere)."""

    def __init__(self, models):
        listing = json.dumps({"object": "list", "data": [{"id": m, "object": "model"} for m in models]}).encode()

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):
                pass

            def do_GET(self):
                found = self.path == "/v1/models"
                self.send_response(200 if found else 404)
                self.send_header("Content-Length", str(len(listing) if found else 0))
                self.end_headers()
                if found:
                    self.wfile.write(listing)

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.root = f"http://127.0.0.1:{self.httpd.server_address[1]}"

    def __enter__(self):
        threading.Thread(target=self.httpd.serve_forever, daemon=True).start()
        return self

    def __exit__(self, *exc):
        self.httpd.shutdown()
        self.httpd.server_close()


def test_openai_server_that_answers_models_passes(capture, monkeypatch):
    monkeypatch.delenv("SADGS_VLM_MODEL", raising=False)
    with ModelsServer(["qwen3-vl-8b"]) as server:
        assert preflight(capture, describer=f"openai:{server.root}/v1").describer == f"openai:{server.root}/v1"


def test_openai_server_that_is_down(capture):
    url = f"http://127.0.0.1:{free_port()}/v1"
    start = time.perf_counter()
    refused(capture, f"{url}/models: no answer", "start the server", "or check the URL", describer=f"openai:{url}")
    assert time.perf_counter() - start < 5.0


def test_openai_url_without_the_api_path(capture):
    with ModelsServer(["m"]) as server:
        refused(capture, f"{server.root}/models: HTTP 404", "end in /v1", describer=f"openai:{server.root}")


def test_openai_server_listing_no_model_and_none_named(capture, monkeypatch):
    monkeypatch.delenv("SADGS_VLM_MODEL", raising=False)
    with ModelsServer([]) as server:
        refused(capture, "cannot tell which model to use", "--priors.vlm-model", describer=f"openai:{server.root}/v1")
        preflight(capture, describer=f"openai:{server.root}/v1", vlm_model="m")


# ---- text encoder -------------------------------------------------------------------------------------


def test_text_encoder_name_that_does_not_parse(capture):
    with pytest.raises(SadgsError, match="text encoder 'clip' not understood") as err:
        preflight(capture, text_encoder="clip")
    assert "\n" not in str(err.value)


def test_missing_hf_clip_folder(capture, tmp_path):
    with pytest.raises(SadgsError, match="hf-clip model directory not found"):
        preflight(capture, text_encoder=f"hf-clip:{tmp_path / 'nope'}")


@pytest.mark.parametrize(
    "name, fragment",
    [("openclip:ViT-Nope/x", "unknown open_clip architecture 'ViT-Nope'"),
     ("openclip:ViT-B-16/laion2b_s34b_b88k", "weights not in the local cache"),
     ("openclip:ViT-B-16/nope.pt", "neither a checkpoint file nor an open_clip pretrained tag")],
    ids=["arch", "uncached-tag", "no-file"],
)
def test_openclip_weights_that_are_not_on_disk(capture, tmp_path, monkeypatch, name, fragment):
    pytest.importorskip("open_clip")
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "empty-hub"))
    with pytest.raises(SadgsError, match=fragment) as err:
        preflight(capture, text_encoder=name)
    assert "\n" not in str(err.value)


def test_openclip_checkpoint_file_is_found_without_loading_it(capture, tmp_path):
    pytest.importorskip("open_clip")
    weights = tmp_path / "clip.pt"
    weights.write_bytes(b"")  # preflight only locates the file: loading it is the stage's work
    preflight(capture, text_encoder=f"openclip:ViT-B-16/{weights}")


SHADOW_SAM2 = {
    "__init__.py": "",
    "build_sam.py": "def build_sam2(*a, **k): pass\ndef build_sam2_video_predictor(*a, **k): pass\n",
    "automatic_mask_generator.py": "class SAM2AutomaticMaskGenerator: pass\n",
    "utils/__init__.py": "",
    "utils/transforms.py": "import torch\nclass SAM2Transforms(torch.nn.Module): pass\n",
    "sam2_image_predictor.py": (
        "import torch\n"
        "class SAM2ImagePredictor:\n"
        "    def __init__(self, model, **kwargs):\n"
        "        self._transforms = torch.jit.script(torch.nn.Identity())\n"
    ),
}
"""A sam2 whose predictor scripts its transforms itself (not through the SAM2Transforms that sadgs builds
eagerly): on a torch without `torch.jit.script` it cannot run, as sam2 1.1.0 could not before sadgs built
its transforms."""


@pytest.mark.skipif(hasattr(torch.jit, "script"), reason="this torch still has torch.jit.script")
def test_run_refuses_a_sam2_that_cannot_run_on_this_torch_before_geometry(capture, tiny_sam2_checkpoint, tmp_path):
    import importlib.metadata
    import os
    import subprocess
    import sys

    shadow = tmp_path / "shadow" / "sam2"
    (shadow / "utils").mkdir(parents=True)
    for name, text in SHADOW_SAM2.items():
        (shadow / name).write_text(text)
    run = tmp_path / "run"
    done = subprocess.run(
        [str(Path(sys.executable).parent / "sadgs"), "run", str(capture), "--out", str(run), "--preset", "demo",
         "--priors.masks", f"sam2:{tiny_sam2_checkpoint},{TINY_SAM2_CONFIG}"],
        capture_output=True, text=True, timeout=300, env={**os.environ, "PYTHONPATH": str(shadow.parent)})
    assert done.returncode == 2, done.stderr[-2000:]
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in done.stderr, done.stderr[-2000:]
    assert f"sam2 {importlib.metadata.version('sam2')} does not run on torch {torch.__version__}" in lines[0]
    assert "torch.jit" in lines[0] and "constraints.txt" in lines[0]
    assert not (run / "geometry").exists()
