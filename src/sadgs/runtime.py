"""One runtime policy for every stage: where tensors live, which rasterizer runs, how many threads.

`RuntimeConfig` (the `--runtime.*` flags) is resolved once per command into a `Runtime`, which every stage
receives: geometry, priors (SAM/SAM2, the VLM, the text encoder), semantic, query and evaluation. No stage
picks a device or a backend of its own.

- device `auto`: the first CUDA GPU when torch sees one, else the CPU; `cpu`, `cuda` or `cuda:N` explicitly.
- backend `auto`: `gsplat` on CUDA (when gsplat imports), the native `cpu` kernel on the CPU (when it
  builds), else the pure-PyTorch `torch` reference.
- threads: torch's intra-op threads, which the native kernel's OpenMP loops also use (0 = torch's default).
- deterministic: fixed-order reductions in the native CPU kernel, so two runs give the same numbers.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import torch

from sadgs.config import RuntimeConfig
from sadgs.errors import SadgsError

DEVICE_PATTERN = re.compile(r"^(auto|cpu|cuda(:\d+)?)$")


@dataclass(frozen=True)
class Runtime:
    """A resolved `RuntimeConfig`: a concrete device and backend."""

    device: torch.device
    backend: str
    """`torch`, `cpu` or `gsplat`: the rasterizer every render of this command uses."""
    threads: int
    deterministic: bool

    def describe(self) -> str:
        threads = f"{self.threads} threads" if self.device.type == "cpu" else "GPU"
        return f"device {self.device}, backend {self.backend}, {threads}{', deterministic' if self.deterministic else ''}"

    def to_dict(self) -> dict[str, object]:
        return {"device": str(self.device), "backend": self.backend, "threads": self.threads,
                "deterministic": self.deterministic}


def resolve_device(name: str) -> torch.device:
    """`auto` → CUDA when available, else CPU; an explicit CUDA device must exist."""
    if not DEVICE_PATTERN.match(name):
        raise SadgsError(f"--runtime.device {name!r}: not a device (use auto, cpu, cuda or cuda:N)")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    device = torch.device(name)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise SadgsError(f"--runtime.device {name}: torch sees no CUDA GPU here "
                             f"(torch {torch.__version__}, CUDA build {torch.version.cuda}; use --runtime.device cpu)")
        index = device.index or 0
        if index >= torch.cuda.device_count():
            raise SadgsError(f"--runtime.device {name}: only {torch.cuda.device_count()} CUDA device(s) "
                             f"(use cuda:0 … cuda:{torch.cuda.device_count() - 1})")
        device = torch.device("cuda", index)
    return device


def resolve_runtime(cfg: RuntimeConfig) -> Runtime:
    """Check the policy against this machine and pin `auto` down; a bad combination is a one-line error."""
    from sadgs.render import cpu_backend, gsplat_backend

    device = resolve_device(cfg.device)
    if cfg.threads < 0:
        raise SadgsError(f"--runtime.threads {cfg.threads}: must be 0 (torch's default) or a positive count")
    backend = cfg.backend
    if backend == "auto":
        if device.type == "cuda":
            backend = "gsplat" if gsplat_backend.available() else "torch"
        else:
            backend = "cpu" if cpu_backend.available() else "torch"
    elif backend == "gsplat":
        if device.type != "cuda":
            raise SadgsError("--runtime.backend gsplat renders on CUDA only (use --runtime.device cuda, or backend auto/cpu/torch)")
        if not gsplat_backend.available():
            raise SadgsError("--runtime.backend gsplat: gsplat does not import (pip install 'sadgs[cuda]')")
    elif backend == "cpu":
        if device.type != "cpu":
            raise SadgsError(f"--runtime.backend cpu is the native CPU kernel, but the device is {device} "
                             "(use --runtime.backend auto or gsplat on CUDA)")
        if not cpu_backend.available():
            backend = "torch"  # the failed build was reported as a warning
    elif backend != "torch":
        raise SadgsError(f"--runtime.backend {backend!r}: choose auto, torch, cpu or gsplat")
    threads = cfg.threads or torch.get_num_threads()
    return Runtime(device=device, backend=backend, threads=threads, deterministic=cfg.deterministic)


def apply_runtime(runtime: Runtime) -> Runtime:
    """Make the process follow the policy (thread count, deterministic kernels); returns it for chaining."""
    from sadgs import render

    if runtime.threads != torch.get_num_threads():
        torch.set_num_threads(runtime.threads)
    render.set_deterministic(runtime.deterministic)
    return runtime


def start_runtime(cfg: RuntimeConfig) -> Runtime:
    """Resolve and apply: what every stage entry point calls first."""
    return apply_runtime(resolve_runtime(cfg))
