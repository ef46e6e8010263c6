"""`sadgs`: one entry point, one subcommand per stage (tyro).

Each subcommand is a dataclass with a `run()` method, defined next to the stage it drives and listed in
`COMMANDS`. Fields named like a section of `PipelineConfig` (`runtime`, `data`, `geometry`, `semantic`, ...)
take their defaults from where the command starts:
- a command on an existing run folder (`RUN`, or `--out` of `run`/`geometry`/`priors`/`demo` when it
  already holds a run) starts from the run's recorded `config.json`: `sadgs eval RUN` decodes with the
  temperature the run was made with. A flag that changes a recorded value is an override: one line says
  what changed and the run's manifest records it.
- otherwise from the preset picked with `--preset paper|offline|demo` (default `paper`, `demo` for `sadgs demo` and `sadgs bench`).
"""

from __future__ import annotations

import dataclasses
import errno
import importlib
import sys
import warnings
from pathlib import Path
from typing import Any, Optional, Sequence

from sadgs.config import SECTION_NAMES, PipelineConfig

COMMANDS: dict[str, tuple[str, str]] = {
    "demo": ("sadgs.pipeline.demo:DemoCommand", "the embedded demo: synthetic scene → full pipeline → report.md"),
    "run": ("sadgs.pipeline.run:RunCommand", "run every stage on a scene (geometry → priors → semantic → queries → eval), resuming complete stages"),
    "config": ("sadgs.pipeline.run:ConfigCommand", "print the resolved config (a preset's, or a run's recorded one) as JSON"),
    "inspect": ("sadgs.scene.inspect:InspectCommand", "show what a capture folder holds (format, cameras, split, points) or what is wrong"),
    "synth": ("sadgs.synthetic.command:SynthCommand", "write a synthetic tabletop scene with ground truth and noisy priors"),
    "poses": ("sadgs.geometry.poses:PosesCommand", "camera poses of a folder of photos or a video (structure from motion, pycolmap) → a COLMAP capture"),
    "points": ("sadgs.geometry.points_stage:PointsCommand", "triangulate sparse points from a capture's known poses (pycolmap) into RUN/points"),
    "geometry": ("sadgs.geometry.commands:GeometryCommand", "train the RGB Gaussian field (3DGS) of a scene"),
    "priors": ("sadgs.priors.commands:PriorsCommand", "2D priors: tracked masks, VLM descriptions, consensus anchors"),
    "semantic": ("sadgs.semantic.commands:SemanticCommand", "train the semantic field on frozen geometry (SAD + GSFL)"),
    "query": ("sadgs.query.commands:QueryCommand", "query a trained semantic field with a text: relevancy maps, masks, localization"),
    "export": ("sadgs.query.commands:ExportCommand", "write the Gaussians a text query selects as a standard 3DGS PLY"),
    "view": ("sadgs.viewer.command:ViewCommand", "open a run in the browser: splats, cameras, text queries that light up objects, export"),
    "eval": ("sadgs.evaluation.run_eval:EvalCommand", "score a run with a published protocol (lerf-ovs, 3d-ovs, ...), optionally sweep T and f_fg"),
    "eval-maps": ("sadgs.evaluation.commands:EvalMapsCommand", "score saved relevancy maps with a published protocol (lerf-ovs, 3d-ovs, ...)"),
    "batch": ("sadgs.pipeline.batch:BatchCommand", "run every scene of a manifest (one after another or on Ray) into run folders and one summary table"),
    "bench": ("sadgs.pipeline.bench:BenchCommand", "synthetic benchmark per tracker failure mode: per-view targets, SAD, SAD+GSFL, gate and EMA ablations over seeds"),
    "doctor": ("sadgs.doctor:DoctorCommand", "check the environment (torch, CUDA, compiler, optional extras)"),
}
"""Subcommand name → (`module:Class`, one-line help). A command is listed only once it works end to end.
Only the chosen command's module is imported, so `sadgs` starts fast."""
REPORTING_COMMANDS = ("semantic", "query", "eval")
"""Commands that add to a run folder without `sadgs run`: the run's report.md/json is rebuilt after them."""


RUN_FIELDS = ("run_dir", "out")
"""The field that names a command's run folder: `RUN` (positional) or `--out`."""
WRITE_ERRORS = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EROFS)


def _preset_from_argv(argv: Sequence[str]) -> Optional[str]:
    """The `--preset` the user typed, if any."""
    for i, arg in enumerate(argv):
        if arg == "--preset" and i + 1 < len(argv):
            return argv[i + 1]
        if arg.startswith("--preset="):
            return arg.split("=", 1)[1]
    return None


def _default_preset(cls: type) -> str:
    """The command's own `preset` default (`sadgs demo` defaults to `demo`), else `paper`."""
    for f in dataclasses.fields(cls):
        if f.name == "preset" and isinstance(f.default, str):
            return f.default
    return "paper"


def _load(spec: str) -> type:
    module_name, class_name = spec.split(":")
    return getattr(importlib.import_module(module_name), class_name)


def _default_instance(cls: type, cfg: PipelineConfig) -> Any:
    """An instance of a command whose config sections (and preset) come from `cfg`, required fields MISSING."""
    import tyro

    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name in SECTION_NAMES:
            kwargs[f.name] = getattr(cfg, f.name)
        elif f.name == "preset":
            kwargs[f.name] = cfg.preset
        elif f.default is not dataclasses.MISSING:
            kwargs[f.name] = f.default
        elif f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
            kwargs[f.name] = f.default_factory()  # type: ignore[misc]
        else:
            kwargs[f.name] = tyro.MISSING
    return cls(**kwargs)


def _run_field(cls: type) -> Optional[str]:
    names = [f.name for f in dataclasses.fields(cls)]
    return next((n for n in RUN_FIELDS if n in names), None)


def _parse(cls: type, name: str, args: list[str], cfg: PipelineConfig) -> Any:
    import tyro

    return tyro.cli(cls, default=_default_instance(cls, cfg), args=args, prog=f"sadgs {name}",
                    description=COMMANDS[name][1])


def parse_command(name: str, cls: type, args: list[str]) -> tuple[Any, Optional[tuple[Path, PipelineConfig]]]:
    """The command with its defaults from the run it names (when that run exists) or from the preset; also
    returns (run folder, recorded config) when it started from a run."""
    from sadgs.config import preset
    from sadgs.errors import SadgsError
    from sadgs.run_folder import RunFolder

    typed_preset = _preset_from_argv(args)
    base = preset(typed_preset or _default_preset(cls))
    command = _parse(cls, name, args, base)
    field_name = _run_field(cls)
    run_path = getattr(command, field_name, None) if field_name else None
    if run_path is None or not RunFolder(run_path).has_config():
        return command, None
    recorded = RunFolder(run_path).load_config()
    if typed_preset is not None and typed_preset != recorded.preset:
        raise SadgsError(f"{run_path}: this run was made with --preset {recorded.preset}, not {typed_preset} "
                         "(drop --preset to continue it, or pass another --out for a new run)")
    return _parse(cls, name, args, recorded), (Path(run_path), recorded)


def report_overrides(name: str, command: Any, run_path: Path, recorded: PipelineConfig) -> list[str]:
    """Print and record the recorded settings that this command's flags change."""
    from sadgs.config import differences, with_sections
    from sadgs.run_folder import RunFolder

    changes = differences(recorded, with_sections(recorded, command))
    if changes:
        print(f"sadgs {name}: overriding {run_path / 'config.json'}: {'; '.join(changes)}", flush=True)
        RunFolder(run_path).record_overrides(name, changes)
    return changes


def _show_warning(message: Warning | str, category: type[Warning], filename: str, lineno: int,
                  file: Any = None, line: Optional[str] = None) -> None:
    """Warnings as one readable line, without the source file and code line Python adds."""
    text = str(message).strip().splitlines()[0] if str(message).strip() else category.__name__
    print(f"sadgs: warning: {text}", file=sys.stderr, flush=True)


def _usage() -> str:
    width = max(len(n) for n in COMMANDS)
    lines = ["usage: sadgs COMMAND [options]   (sadgs COMMAND --help for its options)", "", "commands:"]
    lines += [f"  {name:<{width}}  {help_}" for name, (_, help_) in COMMANDS.items()]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> None:
    """Parse the command line, run the command, and turn user errors into one line and exit code 2."""
    from sadgs.errors import SadgsError

    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        raise SystemExit(0 if argv else 2)
    name, rest = argv[0], argv[1:]
    previous, warnings.showwarning = warnings.showwarning, _show_warning
    try:
        if name not in COMMANDS:
            raise SadgsError(f"unknown command {name!r} (available: {', '.join(COMMANDS)})")
        cls = _load(COMMANDS[name][0])
        command, started_from = parse_command(name, cls, rest)
        if started_from is not None:
            report_overrides(name, command, *started_from)
        code = command.run()
        if started_from is not None and name in REPORTING_COMMANDS:
            from sadgs.pipeline.report import write_run_report
            from sadgs.run_folder import RunFolder

            write_run_report(RunFolder(started_from[0]))
    except SadgsError as exc:
        print(f"sadgs: error: {exc}", file=sys.stderr)
        raise SystemExit(exc.exit_code) from None
    except KeyboardInterrupt:
        print("sadgs: interrupted (rerun the same command to continue)", file=sys.stderr)
        raise SystemExit(130) from None
    except OSError as exc:
        if exc.errno not in WRITE_ERRORS:
            raise
        where = exc.filename or "the run folder"
        print(f"sadgs: error: {where}: {exc.strerror} (free disk space or pass another --out; "
              "rerun to continue, nothing unfinished is marked complete)", file=sys.stderr)
        raise SystemExit(2) from None
    finally:
        warnings.showwarning = previous
    raise SystemExit(int(code or 0))
