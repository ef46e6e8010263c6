"""Which backend describes the tracks (`PriorsConfig.describer`, a spec `kind:target`):
  - `qwen3-vl:<path>`  local Qwen3-VL weights through transformers (`vlm_qwen`);
  - `openai:<base_url>` any OpenAI-compatible chat-completions server: vLLM, Ollama, LM Studio (`vlm_openai`);
  - `file:<json>`      descriptions written by hand, in the descriptions file format (`describe.descriptions_from_file`).
What every backend shares (views, crops, answers, the cache, the loop over tracks) is in `describe`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING


from sadgs.config import PriorsConfig
from sadgs.errors import SadgsError

if TYPE_CHECKING:
    import torch

from sadgs.priors.describe import VisionDescriber


@dataclass
class DescriberSpec:
    kind: str
    """`qwen3-vl`, `openai` or `file`."""
    target: str

    def __str__(self) -> str:
        """The spec as `--priors.describer` takes it (what a run's config.json records)."""
        return f"{self.kind}:{self.target}"


def parse_describer_spec(spec: str) -> DescriberSpec:
    kind, _, target = spec.partition(":")
    if kind not in ("qwen3-vl", "openai", "file") or not target:
        raise SadgsError(f"--priors.describer {spec!r}: expected qwen3-vl:<path>, openai:<base_url> or file:<json>")
    if kind == "openai" and not target.startswith(("http://", "https://")):
        raise SadgsError(
            f"--priors.describer {spec!r}: the server's base URL starts with http:// or https:// (e.g. openai:http://localhost:8000/v1)"
        )
    return DescriberSpec(kind, target)


def build_describer(spec: DescriberSpec, cfg: PriorsConfig, device: torch.device | str) -> VisionDescriber:
    """The VLM backend of a spec; a local model runs on `device` (the runtime's)."""
    if spec.kind == "openai":
        from sadgs.priors.vlm_openai import OpenAIDescriber

        return OpenAIDescriber(spec.target, cfg)
    if spec.kind == "qwen3-vl":
        from sadgs.priors.vlm_qwen import QwenVLDescriber

        return QwenVLDescriber(Path(spec.target), cfg, device)
    raise ValueError(f"{spec.kind} is not a VLM backend")


