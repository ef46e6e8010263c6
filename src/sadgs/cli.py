"""`sadgs`: one entry point, one subcommand per stage (tyro).

Each subcommand is a dataclass with a `run()` method, defined next to the stage it drives and listed in
`COMMANDS`. Fields named like a section of `PipelineConfig` (`data`, `geometry`, `semantic`, ...) take
their defaults from the preset picked with `--preset paper|demo` (default `paper`), so that
`sadgs geometry DATA --out RUN --preset demo --geometry.iterations 500` works as expected.
"""

from __future__ import annotations

import dataclasses
import importlib
import sys
from typing import Any, Sequence

from sadgs.config import SECTION_NAMES

COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("sadgs.pipeline.demo:DemoCommand", "the embedded demo: synthetic scene → full pipeline → report.md"),
    "run": ("sadgs.pipeline.run:RunCommand", "run every stage on a scene (geometry → priors → semantic → queries → eval), resuming complete stages"),
    "inspect": ("sadgs.scene.inspect:InspectCommand", "show what a capture folder holds (format, cameras, split, points) or what is wrong"),
    "synth": ("sadgs.scene.synthetic.command:SynthCommand", "write a synthetic tabletop scene with ground truth and noisy priors"),
    "geometry": ("sadgs.geometry.commands:GeometryCommand", "train the RGB Gaussian field (3DGS) of a scene"),
    "priors": ("sadgs.priors.commands:PriorsCommand", "2D priors: tracked masks, VLM descriptions, consensus anchors"),
    "semantic": ("sadgs.semantic.commands:SemanticCommand", "train the semantic field on frozen geometry (SAD + GSFL)"),
    "query": ("sadgs.query.commands:QueryCommand", "query a trained semantic field with a text: relevancy maps, masks, localization"),
    "export": ("sadgs.query.commands:ExportCommand", "write the Gaussians a text query selects as a standard 3DGS PLY"),
    "eval": ("sadgs.evaluation.run_eval:EvalCommand", "score a run with a published protocol (lerf-ovs, 3d-ovs, ...), optionally sweep T and f_fg"),
    "eval-maps": ("sadgs.evaluation.commands:EvalMapsCommand", "score saved relevancy maps with a published protocol (lerf-ovs, 3d-ovs, ...)"),
    "bench": ("sadgs.pipeline.bench:BenchCommand", "synthetic benchmark: per-view targets, SAD, SAD+GSFL and gate ablations over seeds"),
    "doctor": ("sadgs.doctor:DoctorCommand", "check the environment (torch, CUDA, compiler, optional extras)"),
}
"""Subcommand name → (`module:Class`, one-line help). A command is listed only once it works end to end.
Only the chosen command's module is imported, so `sadgs` starts fast."""


def _preset_from_argv(argv: Sequence[str], default: str = "paper") -> str:
    for i, arg in enumerate(argv):
        if arg == "--preset" and i + 1 < len(argv):
            return argv[i + 1]
        if arg.startswith("--preset="):
            return arg.split("=", 1)[1]
    return default


def _default_preset(cls: type) -> str:
    """The command's own `preset` default (`sadgs demo` defaults to `demo`), else `paper`."""
    for f in dataclasses.fields(cls):
        if f.name == "preset" and isinstance(f.default, str):
            return f.default
    return "paper"


def _load(spec: str) -> type:
    module_name, class_name = spec.split(":")
    return getattr(importlib.import_module(module_name), class_name)


def _default_instance(cls: type, cfg: Any) -> Any:
    """An instance of a command whose config sections come from the preset and whose required fields are MISSING."""
    import tyro

    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name in SECTION_NAMES:
            kwargs[f.name] = getattr(cfg, f.name)
        elif f.default is not dataclasses.MISSING:
            kwargs[f.name] = f.default
        elif f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
            kwargs[f.name] = f.default_factory()  # type: ignore[misc]
        else:
            kwargs[f.name] = tyro.MISSING
    return cls(**kwargs)


def _usage() -> str:
    width = max(len(n) for n in COMMANDS)
    lines = ["usage: sadgs COMMAND [options]   (sadgs COMMAND --help for its options)", "", "commands:"]
    lines += [f"  {name:<{width}}  {help_}" for name, (_, help_) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    """Parse the command line, run the command, and turn user errors into one line and exit code 2."""
    import tyro

    from sadgs.config import preset
    from sadgs.errors import SadgsError

    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        raise SystemExit(0 if argv else 2)
    name, rest = argv[0], argv[1:]
    try:
        if name not in COMMANDS:
            raise SadgsError(f"unknown command {name!r} (available: {', '.join(COMMANDS)})")
        cls = _load(COMMANDS[name][0])
        default = _default_instance(cls, preset(_preset_from_argv(rest, _default_preset(cls))))
        command = tyro.cli(cls, default=default, args=rest, prog=f"sadgs {name}", description=COMMANDS[name][1])
        code = command.run()
    except SadgsError as exc:
        print(f"sadgs: error: {exc}", file=sys.stderr)
        raise SystemExit(exc.exit_code) from None
    except KeyboardInterrupt:
        print("sadgs: interrupted", file=sys.stderr)
        raise SystemExit(130) from None
    raise SystemExit(int(code or 0))
