"""`sadgs batch MANIFEST --out DIR`: every scene of a manifest through `sadgs run`, one after another or as Ray
tasks, with one summary.

    DIR/<scene>/        the scene's run folder, exactly what `sadgs run DATA --out DIR/<scene>` makes
    DIR/<scene>.log     what the scene's runs printed, one block per attempt (pid, host, the stages)
    DIR/summary.json, summary.md, summary_miou.png   (see `batch_summary`), rewritten as scenes finish

`sadgs batch` makes one `Task` (`sadgs.pipeline.tasks`) per manifest scene and runs them with `run_tasks`
(`sadgs.pipeline.runner`: skips, retries, progress, Ctrl-C), as `sadgs bench synthetic` does with its cells.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Optional

import tyro

from sadgs.errors import SadgsError
from sadgs.pipeline.batch_manifest import load_manifest
from sadgs.pipeline.batch_summary import CHART, scene_record, write_summary
from sadgs.pipeline.runner import Executors, check_parallel_options, run_tasks, say
from sadgs.pipeline.tasks import Task
from sadgs.run_folder import RunFolder

RESERVED_NAMES = ("summary.json", "summary.md", CHART)
"""Files of the batch folder that a scene's run folder must not take."""


# ---- the batch ----------------------------------------------------------------------------------------------
def run_batch(
    manifest_path: Path,
    out: Path,
    *,
    ray: Optional[str] = None,
    max_parallel: int = 0,
    retries: int = 1,
    cpus_per_scene: int = 1,
    progress: bool = True,
) -> dict[str, Any]:
    """Run (or continue) every scene of the manifest into `out`; returns summary.json's content."""
    check_parallel_options(ray, max_parallel, retries, cpus_per_scene)
    manifest = load_manifest(manifest_path)
    out = Path(out).resolve()  # Ray workers may run in another working directory
    if out.is_file() or RunFolder(out).has_config():
        raise SadgsError(f"{out}: is {'a file' if out.is_file() else 'a run folder'}, not a batch folder "
                         "(pass another --out)")
    stream = sys.stderr
    records: dict[str, dict[str, Any]] = {}
    tasks: list[Task] = []
    for entry in manifest.scenes:
        if entry.error is None and entry.name in RESERVED_NAMES:
            entry.error = f"{entry.where}: the name {entry.name!r} is taken by the batch's own files (rename the scene)"
        if entry.error is not None:
            records[entry.name] = scene_record("failed", error=entry.error)
            say(f"{entry.name}: failed: {entry.error}", stream)
            continue
        assert entry.cfg is not None and entry.data is not None
        records[entry.name] = scene_record("pending", run=out / entry.name)  # keeps the manifest's order
        tasks.append(Task(name=entry.name, where=entry.where, root=out / entry.name, log=out / f"{entry.name}.log",
                          data=entry.data, cfg=entry.cfg, queries=entry.queries))
    out.mkdir(parents=True, exist_ok=True)
    executors = Executors(ray, cpus_per_scene)
    try:
        run_tasks(executors, tasks, records, max_parallel=max_parallel, retries=retries, progress=progress,
                  stream=stream, on_change=lambda: write_summary(out, manifest.path, records))
    finally:
        executors.close()
    return write_summary(out, manifest.path, records)


@dataclass
class BatchCommand:
    """Run every scene of a manifest (YAML: `scenes: [{name, data, labels?, protocol?, overrides?}]`, shared
    `defaults`) through `sadgs run`, one after another or as Ray tasks; one run folder per scene under DIR,
    DIR/summary.md and summary.json (mIoU, localization, PSNR, stage times, status) and summary_miou.png.
    Failed scenes are retried, then reported; complete scenes are skipped on a rerun. Exit code 1 when a
    scene failed."""

    manifest: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="MANIFEST")]
    """The batch manifest (YAML; see docs/batch.md)."""
    out: Path
    """Batch folder: one run folder per scene, their logs, the summary."""
    ray: Annotated[Optional[str], tyro.conf.arg(metavar="local|auto|ADDRESS")] = None
    """Run each scene as a Ray task: `local` (start Ray on this machine), `auto` (join the cluster this machine
    belongs to) or a cluster ADDRESS (`head:6379`, `ray://head:10001`). Without it, scenes run one after another
    in this process."""
    max_parallel: int = 0
    """With --ray: at most this many scenes at once (0 = as many as the cluster's resources allow)."""
    retries: int = 1
    """Attempts after the first for a scene that crashes or whose worker dies (a user error is not retried)."""
    cpus_per_scene: int = 1
    """With --ray: CPU cores each scene reserves, and the torch threads it runs with."""
    progress: bool = True
    """Show the progress bar over scenes (on a terminal; elsewhere one line per finished scene)."""

    def run(self) -> int:
        summary = run_batch(self.manifest, self.out, ray=self.ray, max_parallel=self.max_parallel,
                            retries=self.retries, cpus_per_scene=self.cpus_per_scene, progress=self.progress)
        print((self.out / "summary.md").read_text())
        print(f"wrote {self.out / 'summary.json'}")
        scenes = summary["scenes"]
        failed = [name for name, s in scenes.items() if s["status"] != "complete"]
        if failed:
            say(f"{len(failed)} of {len(scenes)} scenes not complete ({', '.join(failed)}): see "
                 f"{self.out / 'summary.md'}; rerun the same command to retry them")
        return 1 if failed else 0
