"""A run is a folder: the resolved config, a manifest of stages with their status, each stage's outputs.

Layout (each stage owns one sub-folder):

    RUN/
      config.json      {"sadgs_version", "run_format", "preset", <every PipelineConfig section>}: the config
                       every later command starts from (command-line flags override it and are recorded)
      manifest.json    {"data": ..., "stages": {name: {"status", "started", "finished", "seconds", "outputs"}},
                        "overrides": [{"command", "time", "changes"}]}
      geometry/ priors/ semantic/ query/<slug>/ eval/ cache/text/   per-stage outputs
      report.md, report.json

A stage is `complete` only after all of its outputs were written (each atomically) and the manifest says
so; an interrupted stage stays `running` or `interrupted`, so `sadgs run` knows to redo or resume it.
"""

from __future__ import annotations

import hashlib
import re
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterator

from sadgs import __version__
from sadgs.config import PipelineConfig, preset, to_dict, with_sections
from sadgs.errors import SadgsError, input_error
from sadgs.io import read_json, write_json
from sadgs.typed import SettingError, build

STATUSES = ("running", "interrupted", "failed", "complete")
RUN_FORMAT = 2
"""The layout version of a run folder; a run of another format is refused instead of half-understood.
Format 2 added the runtime and decoding sections and the recorded preset."""


def query_slug(text: str) -> str:
    """A folder name for a query: lowercase words joined by '_', or a hash when nothing is left."""
    slug = re.sub(r"[^a-z0-9]+", "_", text.lower()).strip("_")[:60]
    return slug or "q_" + hashlib.sha1(text.encode("utf-8")).hexdigest()[:8]


def text_cache_dir(run_root: Path) -> Path:
    """Where a run keeps its text embeddings (per encoder and text)."""
    return Path(run_root) / "cache" / "text"


@dataclass
class RunFolder:
    root: Path

    def __post_init__(self) -> None:
        self.root = Path(self.root)

    # ---- paths -------------------------------------------------------------------------------------
    def stage_dir(self, stage: str) -> Path:
        path = self.root / stage
        path.mkdir(parents=True, exist_ok=True)
        return path

    def query_dir(self, text: str) -> Path:
        """Where one query's maps and `query.json` go."""
        return self.root / "query" / query_slug(text)

    @property
    def manifest_path(self) -> Path:
        return self.root / "manifest.json"

    @property
    def config_path(self) -> Path:
        return self.root / "config.json"

    # ---- manifest ----------------------------------------------------------------------------------
    def manifest(self) -> dict[str, Any]:
        if not self.manifest_path.exists():
            return {"stages": {}}
        return read_json(self.manifest_path)

    def _write_manifest(self, manifest: dict[str, Any]) -> None:
        write_json(self.manifest_path, manifest)

    def set_data(self, data: Path | str) -> None:
        manifest = self.manifest()
        manifest["data"] = str(Path(data).resolve())
        self._write_manifest(manifest)

    def check_scene(self, data: Path | str) -> None:
        """A run folder belongs to one scene: refuse to mix another scene's stages into it."""
        recorded = self.manifest().get("data")
        if recorded and Path(recorded) != Path(data).resolve():
            raise input_error(self.root, f"this run was made from {recorded}, not {Path(data).resolve()}",
                              "pass the same scene, or another --out for a new run")

    def data_path(self) -> Path:
        """The scene folder this run was made from (set by the first stage)."""
        data = self.manifest().get("data")
        if not data:
            raise SadgsError(f"{self.manifest_path}: no scene recorded (run `sadgs geometry DATA --out {self.root}` first)")
        return Path(data)

    def stage_status(self, stage: str) -> str | None:
        return self.manifest().get("stages", {}).get(stage, {}).get("status")

    def is_complete(self, stage: str) -> bool:
        """Complete in the manifest and every recorded output still on disk."""
        entry = self.manifest().get("stages", {}).get(stage)
        if not entry or entry.get("status") != "complete":
            return False
        return all((self.root / rel).exists() for rel in entry.get("outputs", []))

    def require_complete(self, stage: str, hint: str) -> None:
        if not self.is_complete(stage):
            raise SadgsError(f"{self.root}: stage '{stage}' is not complete ({hint})")

    def refuse_unfinished(self, stage: str, checkpoint: Path, start_over: str) -> None:
        """A fresh start must not overwrite an interrupted stage's checkpoint unasked: one-line error naming it."""
        if checkpoint.exists() and self.stage_status(stage) in ("running", "interrupted"):
            raise input_error(checkpoint, f"an unfinished {stage} run is here",
                              f"pass --resume to continue it, or {start_over}")

    def mark(self, stage: str, status: str, **fields: Any) -> None:
        if status not in STATUSES:
            raise ValueError(f"unknown stage status {status!r}")
        manifest = self.manifest()
        entry = manifest.setdefault("stages", {}).setdefault(stage, {})
        entry["status"] = status
        entry.update(fields)
        self._write_manifest(manifest)

    @contextmanager
    def stage(self, name: str) -> Iterator["StageRecord"]:
        """Record a stage's status around its work: running → complete | interrupted | failed."""
        self.root.mkdir(parents=True, exist_ok=True)
        record = StageRecord(self, name)
        start = time.time()
        try:  # an interrupt that lands while "running" is written still marks the stage interrupted
            self.mark(name, "running", started=time.strftime("%Y-%m-%dT%H:%M:%S"))
            yield record
        except KeyboardInterrupt:
            self.mark(name, "interrupted", seconds=round(time.time() - start, 3))
            raise
        except BaseException:
            self.mark(name, "failed", seconds=round(time.time() - start, 3))
            raise
        self.mark(
            name,
            "complete",
            finished=time.strftime("%Y-%m-%dT%H:%M:%S"),
            seconds=round(time.time() - start, 3),
            outputs=sorted(record.outputs),
            metrics=record.metrics,
        )

    # ---- config ------------------------------------------------------------------------------------
    def save_config(self, cfg: PipelineConfig) -> None:
        self.root.mkdir(parents=True, exist_ok=True)
        write_json(self.config_path, {**self._stamp(), **to_dict(cfg)})

    @staticmethod
    def _stamp() -> dict[str, Any]:
        """What config.json records beside the config sections: which sadgs and run format made it."""
        return {"sadgs_version": __version__, "run_format": RUN_FORMAT}

    def has_config(self) -> bool:
        return self.config_path.is_file()

    def stage_config(self, data: Path, command: object, preset_name: str) -> PipelineConfig:
        """What a single-stage command runs with: the run's recorded config (the named preset for a new run)
        with the command's sections put in; a run of another capture is a one-line error."""
        self.check_scene(data)
        return with_sections(self.load_config() if self.has_config() else preset(preset_name), command)

    def load_config(self) -> PipelineConfig:
        """The run's recorded config; a folder of another run format is a one-line error."""
        if not self.root.is_dir():
            raise input_error(self.root, "run folder not found", "pass a folder made by `sadgs run` or `sadgs demo`")
        if not self.config_path.exists():
            raise input_error(self.config_path, "not a run folder (no config.json)",
                              "pass a folder made by `sadgs run`, `sadgs geometry` or `sadgs demo`")
        recorded = read_json(self.config_path)
        if not isinstance(recorded, dict):
            raise input_error(self.config_path, "not a sadgs run config (expected a JSON object)")
        made_by = recorded.get("sadgs_version", "a sadgs before 0.1")
        if recorded.get("run_format") != RUN_FORMAT:
            raise input_error(self.config_path, f"made by {made_by} (run format {recorded.get('run_format', 1)}), "
                              f"which this sadgs {__version__} (format {RUN_FORMAT}) does not read",
                              "rerun the capture into a new --out, or use the sadgs that made it")
        settings = {k: v for k, v in recorded.items() if k not in self._stamp()}
        try:
            return build(PipelineConfig, settings)
        except SettingError as exc:
            raise input_error(self.config_path, str(exc), "fix that key, or rerun the capture into a new --out") from None

    def record_overrides(self, command: str, changes: list[str]) -> None:
        """Note in the manifest which recorded settings a command's flags changed."""
        manifest = self.manifest()
        manifest.setdefault("overrides", []).append(
            {"command": command, "time": time.strftime("%Y-%m-%dT%H:%M:%S"), "changes": changes})
        self._write_manifest(manifest)


@dataclass
class StageRecord:
    """What a stage reports while it runs: the outputs it wrote and its key metrics."""

    run: RunFolder
    name: str

    def __post_init__(self) -> None:
        self.outputs: set[str] = set()
        self.metrics: dict[str, Any] = {}

    def output(self, path: Path) -> Path:
        """Register an output file (relative to the run root) that must exist for the stage to be complete."""
        self.outputs.add(str(Path(path).resolve().relative_to(self.run.root.resolve())))
        return path
