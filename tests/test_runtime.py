"""The one runtime policy: how `--runtime.*` resolves on this (CPU-only) machine, and that every stage
uses what it resolved to rather than a rule of its own."""

from __future__ import annotations

import pytest
import torch

from sadgs.config import RuntimeConfig, demo_preset, paper_preset
from sadgs.errors import SadgsError
from sadgs.runtime import resolve_device, resolve_runtime, start_runtime

pytestmark = pytest.mark.skipif(torch.cuda.is_available(), reason="checks the CPU-only resolution")


def test_auto_is_the_cpu_with_the_native_kernel_here():
    runtime = resolve_runtime(RuntimeConfig())
    assert runtime.device == torch.device("cpu")
    assert runtime.backend == "cpu"
    assert runtime.threads == torch.get_num_threads()
    assert "device cpu, backend cpu" in runtime.describe()


def test_explicit_torch_backend_and_threads_are_kept():
    before = torch.get_num_threads()
    try:
        runtime = start_runtime(RuntimeConfig(backend="torch", threads=1, deterministic=True))
        assert (runtime.backend, runtime.threads, runtime.deterministic) == ("torch", 1, True)
        assert torch.get_num_threads() == 1
        from sadgs import render

        assert render.deterministic()
    finally:
        start_runtime(RuntimeConfig(threads=before))


@pytest.mark.parametrize("config, fragment", [
    (RuntimeConfig(device="cuda"), "no CUDA GPU"),
    (RuntimeConfig(device="cuda:3"), "no CUDA GPU"),
    (RuntimeConfig(device="gpu"), "not a device"),
    (RuntimeConfig(backend="gsplat"), "CUDA only"),
    (RuntimeConfig(threads=-1), "threads"),
])
def test_bad_policies_are_one_line_errors(config, fragment):
    with pytest.raises(SadgsError, match=fragment) as error:
        resolve_runtime(config)
    assert "\n" not in str(error.value)


def test_device_strings():
    assert resolve_device("auto") == torch.device("cpu")
    assert resolve_device("cpu") == torch.device("cpu")


def test_the_demo_preset_is_deterministic_and_the_paper_preset_is_not():
    assert demo_preset().runtime.deterministic and not paper_preset().runtime.deterministic
    assert demo_preset().runtime.device == paper_preset().runtime.device == "auto"
