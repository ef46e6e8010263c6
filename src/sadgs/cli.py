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
from typing import Annotated, Any, Sequence, Union

COMMANDS: dict[str, str] = {
    "doctor": "sadgs.doctor:DoctorCommand",
    "inspect": "sadgs.scene.inspect:InspectCommand",
}
"""Subcommand name → `module:Class`. A command is listed only once it works end to end."""

SECTION_NAMES = {f.name for f in dataclasses.fields(__import__("sadgs.config", fromlist=["PipelineConfig"]).PipelineConfig)}


def _preset_from_argv(argv: Sequence[str]) -> str:
    for i, arg in enumerate(argv):
        if arg == "--preset" and i + 1 < len(argv):
            return argv[i + 1]
        if arg.startswith("--preset="):
            return arg.split("=", 1)[1]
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


def build_parser_types(preset_name: str) -> Any:
    import tyro

    from sadgs.config import preset

    cfg = preset(preset_name)
    variants = []
    for name, spec in COMMANDS.items():
        cls = _load(spec)
        variants.append(Annotated[cls, tyro.conf.subcommand(name, default=_default_instance(cls, cfg), description=(cls.__doc__ or "").strip().splitlines()[0])])
    return Union[tuple(variants)]  # type: ignore[return-value]


def main(argv: Sequence[str] | None = None) -> None:
    """Parse the command line, run the command, and turn user errors into one line and exit code 2."""
    import tyro

    from sadgs.errors import SadgsError

    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        command_type = build_parser_types(_preset_from_argv(argv))
        command = tyro.cli(command_type, args=argv, prog="sadgs", config=(tyro.conf.FlagConversionOff,))
        code = command.run()
    except SadgsError as exc:
        print(f"sadgs: error: {exc}", file=sys.stderr)
        raise SystemExit(exc.exit_code) from None
    except KeyboardInterrupt:
        print("sadgs: interrupted", file=sys.stderr)
        raise SystemExit(130) from None
    raise SystemExit(int(code or 0))
