"""`sadgs batch MANIFEST --out DIR`: every scene of a manifest through `sadgs run`, one after another or as Ray
tasks, with one summary.

    DIR/<scene>/        the scene's run folder, exactly what `sadgs run DATA --out DIR/<scene>` makes
    DIR/<scene>.log     what the scene's runs printed, one block per attempt (pid, host, the stages)
    DIR/summary.json, summary.md, summary_miou.png   (see `batch_summary`), rewritten as scenes finish

Each scene runs `sadgs.pipeline.run.run_pipeline` with the config the manifest gives it (`batch_manifest`).
A scene is skipped when its run folder is complete for that config (the same test `sadgs run` uses to skip
stages). A scene whose run raises anything but a user error (`SadgsError`: the same input fails the same
way) or whose worker dies is retried `--retries` times; the retry continues the run folder, so stages resume
from their checkpoints. Ctrl-C stops every scene (their stages stay resumable) and a rerun continues.
"""

from __future__ import annotations

import contextlib
import os
import socket
import sys
import threading
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Optional, Protocol, TextIO

import tyro

from sadgs.errors import SadgsError
from sadgs.pipeline.batch_manifest import SceneEntry, load_manifest
from sadgs.pipeline.batch_summary import CHART, scene_record, write_summary
from sadgs.runs import RunFolder

RESERVED_NAMES = ("summary.json", "summary.md", CHART)
"""Files of the batch folder that a scene's run folder must not take."""
REFRESH_S = 1.0
"""How often the progress bar re-reads the running scenes' manifests for their current stage."""


def _say(message: str, stream: Optional[TextIO] = None) -> None:
    print(f"sadgs batch: {message}", file=stream or sys.stderr, flush=True)


# ---- one scene ------------------------------------------------------------------------------------------
def run_scene(entry: SceneEntry, root: Path, log_path: Path, attempt: int) -> dict[str, Any]:
    """One attempt at a scene: `run_pipeline` into `root` with its output appended to `log_path`.

    Returns {"status": "complete", "numbers": report.json} or {"status": "failed", "error": one line,
    "retry": whether another attempt can help}. This is the body of a Ray task, too."""
    from sadgs.io import read_json
    from sadgs.pipeline.run import run_pipeline

    assert entry.cfg is not None and entry.data is not None
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "a", buffering=1, encoding="utf-8") as log, \
            contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
        print(f"--- sadgs batch: {entry.name}, attempt {attempt}, pid {os.getpid()} on {socket.gethostname()}, "
              f"{time.strftime('%Y-%m-%dT%H:%M:%S')} ---", flush=True)
        try:
            run_pipeline(entry.data, root, entry.cfg, queries=entry.queries, progress=False)
        except SadgsError as exc:
            print(f"sadgs: error: {exc}", flush=True)
            return {"status": "failed", "error": str(exc), "retry": False}
        except Exception as exc:  # a crash of this attempt: its traceback goes to the log, the scene is retried
            traceback.print_exc()
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
            return {"status": "failed", "error": f"{type(exc).__name__}: {first} (traceback in {log_path})", "retry": True}
    return {"status": "complete", "numbers": read_json(root / "report.json")}


def scene_complete(entry: SceneEntry, root: Path) -> bool:
    """Whether `sadgs run` would skip every step of this scene: the same checks it makes before each stage."""
    from sadgs.pipeline.run import STAGE_SECTIONS, eval_complete, prepare_config, queries_complete

    assert entry.cfg is not None and entry.data is not None
    run = RunFolder(root)
    if not run.has_config() or not (root / "report.json").is_file():
        return False
    try:
        run.check_scene(entry.data)
        cfg = prepare_config(run, entry.cfg, entry.data)
    except SadgsError:  # the run would refuse: running it reports why
        return False
    if not all(run.is_complete(stage) for stage in STAGE_SECTIONS):
        return False
    if entry.queries and not queries_complete(run, entry.queries, cfg):
        return False
    return cfg.evaluation.labels is None or eval_complete(run, cfg)


# ---- where scenes run -----------------------------------------------------------------------------------
@dataclass
class Job:
    entry: SceneEntry
    attempt: int
    started: float


class Executor(Protocol):
    parallel: bool
    """Whether several jobs run at once (else `wait` runs one job in this thread)."""

    def place(self, entry: SceneEntry) -> SceneEntry:
        """The entry as it will run here (its runtime pinned to the resources it gets); SadgsError if it cannot."""

    def start(self, job: Job) -> None: ...

    def wait(self, timeout: float) -> list[tuple[Job, dict[str, Any]]]:
        """Jobs that finished within `timeout` seconds, with run_scene's result."""

    def cancel(self) -> None:
        """Stop every running job (their stages stay resumable)."""

    def close(self) -> None: ...


class SequentialExecutor:
    """Scenes one after another in this process, with the manifest's runtime as it is."""

    parallel = False

    def __init__(self, out: Path) -> None:
        self.out = out
        self.queue: list[Job] = []

    def place(self, entry: SceneEntry) -> SceneEntry:
        return entry

    def start(self, job: Job) -> None:
        self.queue.append(job)

    def wait(self, timeout: float) -> list[tuple[Job, dict[str, Any]]]:
        if not self.queue:
            return []
        job = self.queue.pop(0)
        return [(job, run_scene(job.entry, self.out / job.entry.name, self.out / f"{job.entry.name}.log", job.attempt))]

    def cancel(self) -> None:
        self.queue.clear()

    def close(self) -> None:
        pass


# ---- progress ---------------------------------------------------------------------------------------------
class Board:
    """One bar over the scenes; its text names each running scene's current stage (read from its manifest)."""

    def __init__(self, out: Path, total: int, done: int, enabled: bool, stream: TextIO) -> None:
        from tqdm import tqdm

        self.out = out
        self.stream = stream
        self.running: dict[str, float] = {}
        self.lock = threading.Lock()
        self.bar = tqdm(total=total, initial=done, desc="sadgs batch", unit="scene", file=stream,
                        disable=not (enabled and stream.isatty()), dynamic_ncols=True, leave=True)

    def stage_of(self, name: str, since: float) -> str:
        run, log = RunFolder(self.out / name), self.out / f"{name}.log"
        try:
            if not run.manifest_path.is_file() or run.manifest_path.stat().st_mtime < since:
                return "starting" if log.is_file() and log.stat().st_mtime >= since else "waiting"
            stages = run.manifest().get("stages", {})
        except (OSError, SadgsError):
            return "starting"
        current = [stage for stage, entry in stages.items() if entry.get("status") == "running"]
        return current[-1] if current else "starting"

    def refresh(self) -> None:
        with self.lock:
            text = ", ".join(f"{name}: {self.stage_of(name, since)}" for name, since in self.running.items())
            self.bar.set_postfix_str(text, refresh=True)

    def begin(self, name: str, since: float) -> None:
        with self.lock:
            self.running[name] = since

    def end(self, name: str, line: str, counted: bool) -> None:
        with self.lock:
            self.running.pop(name, None)
            if counted:
                self.bar.update(1)
            self.bar.write(f"sadgs batch: {line}", file=self.stream)

    def close(self) -> None:
        self.bar.close()


@contextlib.contextmanager
def refreshing(board: Board, active: bool):
    """While a scene blocks this thread, a helper thread keeps the bar's stages current."""
    stop = threading.Event()

    def loop() -> None:
        while not stop.wait(REFRESH_S):
            board.refresh()

    thread = threading.Thread(target=loop, daemon=True) if active else None
    if thread:
        thread.start()
    try:
        yield
    finally:
        stop.set()
        if thread:
            thread.join()


# ---- the batch ----------------------------------------------------------------------------------------------
def _outcome(record: dict[str, Any]) -> str:
    if record["status"] == "complete":
        numbers = [f"mIoU {100 * record['miou']:.1f}%" if record["miou"] is not None else None,
                   f"PSNR {record['psnr']:.2f} dB" if record["psnr"] is not None else None]
        return ", ".join(n for n in numbers if n) or "no evaluation"
    return record["error"] or record["status"]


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
    if retries < 0:
        raise SadgsError(f"--retries {retries}: must be 0 or more")
    if max_parallel < 0:
        raise SadgsError(f"--max-parallel {max_parallel}: must be 0 (as many as the resources allow) or more")
    if ray is None and max_parallel > 1:
        raise SadgsError(f"--max-parallel {max_parallel}: scenes run one after another without --ray "
                         "(pass --ray local to run them in parallel on this machine)")
    if cpus_per_scene < 1:
        raise SadgsError(f"--cpus-per-scene {cpus_per_scene}: must be at least 1")
    if ray is None and cpus_per_scene != 1:
        raise SadgsError(f"--cpus-per-scene {cpus_per_scene}: reserves cores for Ray tasks (pass --ray, or set "
                         "`runtime: {threads: N}` in the manifest for scenes one after another)")
    manifest = load_manifest(manifest_path)
    out = Path(out)
    if out.is_file() or RunFolder(out).has_config():
        raise SadgsError(f"{out}: is {'a file' if out.is_file() else 'a run folder'}, not a batch folder "
                         "(pass another --out)")
    stream = sys.stderr
    records: dict[str, dict[str, Any]] = {}
    todo: list[SceneEntry] = []
    for entry in manifest.scenes:
        root = out / entry.name
        if entry.error is None and entry.name in RESERVED_NAMES:
            entry.error = f"{entry.where}: the name {entry.name!r} is taken by the batch's own files (rename the scene)"
        if entry.error is not None:
            records[entry.name] = scene_record("failed", error=entry.error)
            _say(f"{entry.name}: failed: {entry.error}", stream)
        elif scene_complete(entry, root):
            from sadgs.io import read_json

            records[entry.name] = scene_record("complete", numbers=read_json(root / "report.json"), skipped=True, run=root)
            _say(f"{entry.name}: complete, skipped", stream)
        else:
            records[entry.name] = scene_record("pending", run=root)
            todo.append(entry)
    if todo:
        executor: Executor
        if ray is None:
            executor = SequentialExecutor(out)
        else:
            from sadgs.pipeline.batch_ray import RayExecutor

            executor = RayExecutor(ray, out, cpus_per_scene)
        try:
            out.mkdir(parents=True, exist_ok=True)
            write_summary(out, manifest.path, records)
            _run_jobs(executor, todo, records, out, manifest.path, max_parallel, retries, progress, stream)
        finally:
            executor.close()
    summary = write_summary(out, manifest.path, records)
    return summary


def _run_jobs(executor: Executor, todo: list[SceneEntry], records: dict[str, dict[str, Any]], out: Path,
              manifest: Path, max_parallel: int, retries: int, progress: bool, stream: TextIO) -> None:
    queue: list[Job] = []
    for entry in todo:
        try:
            queue.append(Job(executor.place(entry), 1, 0.0))
        except SadgsError as exc:
            records[entry.name] = scene_record("failed", error=str(exc))
            _say(f"{entry.name}: failed: {exc}", stream)
    finished = sum(r["status"] in ("complete", "failed") for r in records.values())
    board = Board(out, len(records), finished, progress, stream)
    running: dict[str, Job] = {}
    limit = (max_parallel or len(queue)) if executor.parallel else 1
    try:
        while queue or running:
            while queue and len(running) < limit:
                job = queue.pop(0)
                job.started = time.time()
                executor.start(job)
                running[job.entry.name] = job
                board.begin(job.entry.name, job.started)
            board.refresh()
            with refreshing(board, not executor.parallel):
                done = executor.wait(REFRESH_S)
            for job, result in done:
                name = job.entry.name
                del running[name]
                if result["status"] == "complete":
                    records[name] = scene_record("complete", numbers=result["numbers"], attempts=job.attempt, run=out / name)
                elif result["retry"] and job.attempt <= retries:
                    board.end(name, f"{name}: attempt {job.attempt} failed ({result['error']}), retrying", counted=False)
                    queue.insert(0, Job(job.entry, job.attempt + 1, 0.0))
                    continue
                else:
                    records[name] = scene_record("failed", error=result["error"], attempts=job.attempt, run=out / name)
                board.end(name, f"{name}: {records[name]['status']} ({_outcome(records[name])})", counted=True)
                write_summary(out, manifest, records)
    except KeyboardInterrupt:
        executor.cancel()
        for name, job in running.items():
            records[name] = scene_record("interrupted", attempts=job.attempt, run=out / name)
        write_summary(out, manifest, records)
        raise
    finally:
        board.close()


@dataclass
class BatchCommand:
    """Run every scene of a manifest (YAML: `scenes: [{name, data, labels?, protocol?, overrides?}]`, shared
    `defaults`) through `sadgs run`, one after another or as Ray tasks; one run folder per scene under DIR,
    DIR/summary.md and summary.json (mIoU, localization, PSNR, stage times, status) and summary_miou.png.
    Failed scenes are retried, then reported; complete scenes are skipped on a rerun. Exit code 1 when a
    scene failed."""

    manifest: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="MANIFEST")]
    """The batch manifest (YAML; see the README's "Many scenes: sadgs batch")."""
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
            _say(f"{len(failed)} of {len(scenes)} scenes not complete ({', '.join(failed)}): see "
                 f"{self.out / 'summary.md'}; rerun the same command to retry them")
        return 1 if failed else 0
