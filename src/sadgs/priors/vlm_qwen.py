"""Descriptions from local Qwen3-VL weights through transformers: `qwen3-vl:<path>`."""

from __future__ import annotations

import io
import re
from pathlib import Path
from typing import TYPE_CHECKING, Any


from sadgs.config import PriorsConfig
from sadgs.errors import SadgsError, input_error
from sadgs.io import read_json

if TYPE_CHECKING:
    import torch

QWEN3_VL_TRANSFORMERS = (4, 57)
"""The first transformers release with Qwen3-VL."""


def check_qwen_folder(path: Path) -> None:
    """Check a Qwen3-VL folder without loading it: its config.json parses and names a Qwen3-VL model, weights
    lie next to it, and the installed transformers knows the architecture."""
    config_path = path / "config.json"
    if not config_path.is_file():
        raise input_error(path, "no Qwen3-VL weights here (config.json missing)",
                          "download e.g. Qwen/Qwen3-VL-8B-Instruct to this folder, or pass --priors.describer qwen3-vl:<model dir>")
    config = read_json(config_path)
    model_type = config.get("model_type") if isinstance(config, dict) else None
    if model_type != "qwen3_vl":
        raise input_error(
            config_path, f"model_type {model_type!r} is not a Qwen3-VL model ('qwen3_vl')", "give a Qwen3-VL folder, e.g. Qwen/Qwen3-VL-8B-Instruct"
        )
    if not any(path.glob("*.safetensors")):
        raise input_error(path, "no *.safetensors weights next to config.json", "finish the download into this folder")
    from importlib.metadata import PackageNotFoundError, version

    try:
        installed = version("transformers")
    except PackageNotFoundError:
        installed = None
    if installed is None or tuple(int(n) for n in re.findall(r"\d+", installed)[:2]) < QWEN3_VL_TRANSFORMERS:
        wanted = ".".join(map(str, QWEN3_VL_TRANSFORMERS))
        raise SadgsError(f"qwen3-vl descriptions need transformers >= {wanted} (found {installed or 'none'}; pip install 'sadgs[vlm]')")


class QwenVLDescriber:
    """Local Qwen3-VL weights through transformers (`Qwen3VLForConditionalGeneration` + `AutoProcessor`)."""

    backend = "qwen3-vl"

    def __init__(self, path: Path, cfg: PriorsConfig, device: torch.device | str):
        """Load the weights onto `device` (the runtime's): bfloat16 on CUDA, float32 on the CPU."""
        path = Path(path).expanduser()
        check_qwen_folder(path)
        import torch
        from transformers import AutoProcessor, Qwen3VLForConditionalGeneration

        self.cfg = cfg
        self.model = path.name
        self.device = torch.device(device)
        dtype = torch.bfloat16 if self.device.type == "cuda" else torch.float32
        self.processor = AutoProcessor.from_pretrained(str(path))
        self.net = Qwen3VLForConditionalGeneration.from_pretrained(str(path), dtype=dtype).to(self.device).eval()

    def ask(self, image_png: bytes, prompt: str, temperature: float) -> Any:
        import torch
        from PIL import Image

        image = Image.open(io.BytesIO(image_png)).convert("RGB")
        messages = [{"role": "user", "content": [{"type": "image", "image": image}, {"type": "text", "text": prompt}]}]
        inputs = self.processor.apply_chat_template(
            messages, tokenize=True, add_generation_prompt=True, return_dict=True, return_tensors="pt"
        ).to(self.device)
        sampling = {"do_sample": True, "temperature": temperature} if temperature > 0 else {"do_sample": False}
        with torch.inference_mode():
            generated = self.net.generate(**inputs, max_new_tokens=self.cfg.max_new_tokens, **sampling)
        new_tokens = generated[:, inputs["input_ids"].shape[1] :]
        return self.processor.batch_decode(new_tokens, skip_special_tokens=True)[0]


