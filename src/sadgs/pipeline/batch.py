"""`sadgs batch MANIFEST --out DIR`: every scene of a manifest through `sadgs run`, one after another or as Ray
tasks, with one summary.

    DIR/<scene>/        the scene's run folder, exactly what `sadgs run DATA --out DIR/<scene>` makes
    DIR/<scene>.log     what the scene's runs printed, one block per attempt (pid, host, the stages)
    DIR/summary.json, summary.md, summary_miou.png   (see `batch_summary`), rewritten as scenes finish

The unit of work is a `Task`: `run_pipeline` of one capture into one run folder (optionally only up to a
stage, after a cheap step that makes its input, as `sadgs bench synthetic` needs). `run_tasks` runs a list of
them on an executor (this process, or Ray tasks) with retries, progress and Ctrl-C handling; `sadgs batch`
makes one task per manifest scene, `sadgs bench synthetic` one per seed, failure mode and cell.
A task is skipped when its run folder is complete for that config (the same test `sadgs run` uses to skip
stages). A task whose run raises anything but a user error (`SadgsError`: the same input fails the same
way) or whose worker dies is retried `--retries` times; the retry continues the run folder, so stages resume
from their checkpoints. Ctrl-C stops every task (their stages stay resumable) and a rerun continues.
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
from typing import Annotated, Any, Callable, Optional, Protocol, TextIO

import tyro

from sadgs.config import PipelineConfig
from sadgs.errors import SadgsError
from sadgs.pipeline.batch_manifest import load_manifest
from sadgs.pipeline.batch_summary import CHART, scene_record, write_summary
from sadgs.runs import RunFolder

RESERVED_NAMES = ("summary.json", "summary.md", CHART)
"""Files of the batch folder that a scene's run folder must not take."""
REFRESH_S = 1.0
"""How often the progress bar re-reads the running tasks' manifests for their current stage."""


def _say(message: str, stream: Optional[TextIO] = None, prefix: str = "sadgs batch") -> None:
    print(f"{prefix}: {message}", file=stream or sys.stderr, flush=True)


# ---- one task -------------------------------------------------------------------------------------------
@dataclass
class Task:
    """One unit of work: `run_pipeline(data, root, cfg, queries)`, up to `stop_after` when set.

    `prepare`, when set, runs first in the worker (inside the task's log): a cheap step that makes the task's
    input, such as generating a synthetic scene or linking a shared stage; it must be picklable for Ray."""

    name: str
    where: str
    """How errors name the task (a manifest entry, a benchmark cell)."""
    root: Path
    log: Path
    data: Path
    cfg: PipelineConfig
    queries: tuple[str, ...] = ()
    stop_after: Optional[str] = None
    prepare: Optional[Callable[[], Any]] = None


def run_task(task: Task, attempt: int) -> dict[str, Any]:
    """One attempt at a task, its output appended to `task.log`.

    Returns {"status": "complete", "numbers": report.json} or {"status": "failed", "error": one line,
    "retry": whether another attempt can help}. This is the body of a Ray task, too."""
    from sadgs.io import read_json
    from sadgs.pipeline.run import run_pipeline

    task.log.parent.mkdir(parents=True, exist_ok=True)
    with open(task.log, "a", buffering=1, encoding="utf-8") as log, \
            contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
        print(f"--- sadgs batch: {task.name}, attempt {attempt}, pid {os.getpid()} on {socket.gethostname()}, "
              f"{time.strftime('%Y-%m-%dT%H:%M:%S')} ---", flush=True)
        try:
            if task.prepare is not None:
                task.prepare()
            run_pipeline(task.data, task.root, task.cfg, queries=task.queries, progress=False, stop_after=task.stop_after)
        except SadgsError as exc:
            print(f"sadgs: error: {exc}", flush=True)
            return {"status": "failed", "error": str(exc), "retry": False}
        except Exception as exc:  # a crash of this attempt: its traceback goes to the log, the task is retried
            traceback.print_exc()
            first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
            return {"status": "failed", "error": f"{type(exc).__name__}: {first} (traceback in {task.log})", "retry": True}
    return {"status": "complete", "numbers": read_json(task.root / "report.json")}


def task_complete(task: Task) -> bool:
    """Whether `run_pipeline` would skip every step of this task: the same checks it makes before each stage."""
    from sadgs.evaluation.run_eval import eval_stage_name
    from sadgs.pipeline.run import eval_complete, prepare_config, queries_complete, run_capture, stage_names

    run = RunFolder(task.root)
    if not Path(task.data).exists() or not run.has_config() or not (task.root / "report.json").is_file():
        return False  # a missing capture (e.g. a generated scene that was deleted) is made again by `prepare`
    try:
        find_poses, data = run_capture(run, Path(task.data))
        run.check_scene(data)
        cfg = prepare_config(run, task.cfg, data)
    except SadgsError:  # the run would refuse: running it reports why
        return False
    checks: dict[str, Callable[[], bool]] = {
        "query": lambda: queries_complete(run, task.queries, cfg),
        eval_stage_name(cfg.evaluation.protocol): lambda: eval_complete(run, cfg),
    }
    names = stage_names(find_poses, bool(task.queries), cfg)
    if task.stop_after in names:
        names = names[:names.index(task.stop_after) + 1]
    return all(checks[name]() if name in checks else run.is_complete(name) for name in names)


# ---- where scenes run -----------------------------------------------------------------------------------
@dataclass
class Job:
    task: Task
    attempt: int
    started: float


class Executor(Protocol):
    parallel: bool
    """Whether several jobs run at once (else `wait` runs one job in this thread)."""

    def place(self, task: Task) -> Task:
        """The task as it will run here (its runtime pinned to the resources it gets); SadgsError if it cannot."""

    def start(self, job: Job) -> None: ...

    def wait(self, timeout: float) -> list[tuple[Job, dict[str, Any]]]:
        """Jobs that finished within `timeout` seconds, with run_task's result."""

    def cancel(self) -> None:
        """Stop every running job (their stages stay resumable)."""

    def close(self) -> None: ...


class SequentialExecutor:
    """Tasks one after another in this process, with their runtime as it is."""

    parallel = False

    def __init__(self) -> None:
        self.queue: list[Job] = []

    def place(self, task: Task) -> Task:
        return task

    def start(self, job: Job) -> None:
        self.queue.append(job)

    def wait(self, timeout: float) -> list[tuple[Job, dict[str, Any]]]:
        if not self.queue:
            return []
        job = self.queue.pop(0)
        return [(job, run_task(job.task, job.attempt))]

    def cancel(self) -> None:
        self.queue.clear()

    def close(self) -> None:
        pass


# ---- progress ---------------------------------------------------------------------------------------------
class Board:
    """One bar over the tasks; its text names each running task's current stage (read from its manifest)."""

    def __init__(self, total: int, done: int, enabled: bool, stream: TextIO, desc: str = "sadgs batch",
                 unit: str = "scene") -> None:
        from tqdm import tqdm

        self.stream = stream
        self.desc = desc
        self.running: dict[str, tuple[Task, float]] = {}
        self.lock = threading.Lock()
        self.bar = tqdm(total=total, initial=done, desc=desc, unit=unit, file=stream,
                        disable=not (enabled and stream.isatty()), dynamic_ncols=True, leave=True)

    @staticmethod
    def stage_of(task: Task, since: float) -> str:
        run = RunFolder(task.root)
        try:
            if not run.manifest_path.is_file() or run.manifest_path.stat().st_mtime < since:
                return "starting" if task.log.is_file() and task.log.stat().st_mtime >= since else "waiting"
            stages = run.manifest().get("stages", {})
        except (OSError, SadgsError):
            return "starting"
        current = [stage for stage, entry in stages.items() if entry.get("status") == "running"]
        return current[-1] if current else "starting"

    def refresh(self) -> None:
        with self.lock:
            text = ", ".join(f"{name}: {self.stage_of(task, since)}" for name, (task, since) in self.running.items())
            self.bar.set_postfix_str(text, refresh=True)

    def begin(self, task: Task, since: float) -> None:
        with self.lock:
            self.running[task.name] = (task, since)

    def end(self, name: str, line: str, counted: bool) -> None:
        with self.lock:
            self.running.pop(name, None)
            if counted:
                self.bar.update(1)
            self.bar.write(f"{self.desc}: {line}", file=self.stream)

    def close(self) -> None:
        self.bar.close()


@contextlib.contextmanager
def refreshing(board: Board, active: bool):
    """While a task blocks this thread, a helper thread keeps the bar's stages current."""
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


# ---- running tasks ----------------------------------------------------------------------------------------
def check_parallel_options(ray: Optional[str], max_parallel: int, retries: int, cpus_per_task: int,
                           unit: str = "scenes", cpus_flag: str = "--cpus-per-scene") -> None:
    """The flags `sadgs batch` and `sadgs bench synthetic` share, checked before any work."""
    if retries < 0:
        raise SadgsError(f"--retries {retries}: must be 0 or more")
    if max_parallel < 0:
        raise SadgsError(f"--max-parallel {max_parallel}: must be 0 (as many as the resources allow) or more")
    if ray is None and max_parallel > 1:
        raise SadgsError(f"--max-parallel {max_parallel}: {unit} run one after another without --ray "
                         "(pass --ray local to run them in parallel on this machine)")
    if cpus_per_task < 1:
        raise SadgsError(f"{cpus_flag} {cpus_per_task}: must be at least 1")
    if ray is None and cpus_per_task != 1:
        raise SadgsError(f"{cpus_flag} {cpus_per_task}: reserves cores for Ray tasks (pass --ray, or set "
                         "the runtime's threads for work one after another)")


class Executors:
    """The executor of `sadgs batch` and `sadgs bench synthetic`, opened the first time a task needs one: this
    process (`ray` None) or Ray tasks on a local or joined cluster, so Ray starts only when there is work. One
    instance serves every phase of a run; `close` shuts it down if it was opened."""

    def __init__(self, ray: Optional[str], cpus_per_task: int, cpus_flag: str = "--cpus-per-scene") -> None:
        self.ray = ray
        self.cpus_per_task = cpus_per_task
        self.cpus_flag = cpus_flag
        self.opened: Optional[Executor] = None

    def get(self) -> Executor:
        if self.opened is None:
            if self.ray is None:
                self.opened = SequentialExecutor()
            else:
                from sadgs.pipeline.batch_ray import RayExecutor

                self.opened = RayExecutor(self.ray, self.cpus_per_task, self.cpus_flag)
        return self.opened

    def close(self) -> None:
        if self.opened is not None:
            self.opened.close()
            self.opened = None


def _outcome(record: dict[str, Any]) -> str:
    if record["status"] == "complete":
        numbers = [f"mIoU {100 * record['miou']:.1f}%" if record["miou"] is not None else None,
                   f"PSNR {record['psnr']:.2f} dB" if record["psnr"] is not None else None]
        return ", ".join(n for n in numbers if n) or "complete"
    return record["error"] or record["status"]


def run_tasks(
    executors: Executors,
    tasks: list[Task],
    records: dict[str, dict[str, Any]],
    *,
    max_parallel: int = 0,
    retries: int = 1,
    progress: bool = True,
    stream: Optional[TextIO] = None,
    desc: str = "sadgs batch",
    unit: str = "scene",
    on_change: Callable[[], None] = lambda: None,
) -> None:
    """Run the tasks that are not complete; `records[task.name]` (the batch summary's scene records) says how
    each ended. Complete tasks are recorded as skipped; the executor opens only when a task is left to run.
    `on_change` runs once the skipped tasks are recorded, after every task that ends, and on Ctrl-C (so the
    summary is always current)."""
    from sadgs.io import read_json

    stream = stream or sys.stderr
    queue: list[Job] = []
    for task in tasks:
        if task_complete(task):
            records[task.name] = scene_record("complete", numbers=read_json(task.root / "report.json"), skipped=True,
                                              run=task.root)
            _say(f"{task.name}: complete, skipped", stream, desc)
            continue
        executor = executors.get()  # an executor that cannot open (say, an unreachable Ray address) stops the run
        try:
            queue.append(Job(executor.place(task), 1, 0.0))
            records[task.name] = scene_record("pending", run=task.root)
        except SadgsError as exc:
            records[task.name] = scene_record("failed", error=str(exc))
            _say(f"{task.name}: failed: {exc}", stream, desc)
    on_change()
    if not queue:
        return
    executor = executors.get()
    board = Board(len(tasks), len(tasks) - len(queue), progress, stream, desc, unit)
    running: dict[str, Job] = {}
    limit = (max_parallel or len(queue)) if executor.parallel else 1
    try:
        while queue or running:
            while queue and len(running) < limit:
                job = queue.pop(0)
                job.started = time.time()
                executor.start(job)
                running[job.task.name] = job
                board.begin(job.task, job.started)
            board.refresh()
            with refreshing(board, not executor.parallel):
                done = executor.wait(REFRESH_S)
            for job, result in done:
                name = job.task.name
                del running[name]
                if result["status"] == "complete":
                    records[name] = scene_record("complete", numbers=result["numbers"], attempts=job.attempt,
                                                 run=job.task.root)
                elif result["retry"] and job.attempt <= retries:
                    board.end(name, f"{name}: attempt {job.attempt} failed ({result['error']}), retrying", counted=False)
                    queue.insert(0, Job(job.task, job.attempt + 1, 0.0))
                    continue
                else:
                    records[name] = scene_record("failed", error=result["error"], attempts=job.attempt, run=job.task.root)
                board.end(name, f"{name}: {records[name]['status']} ({_outcome(records[name])})", counted=True)
                on_change()
    except KeyboardInterrupt:
        executor.cancel()
        for name, job in running.items():
            records[name] = scene_record("interrupted", attempts=job.attempt, run=job.task.root)
        on_change()
        raise
    finally:
        board.close()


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
            _say(f"{entry.name}: failed: {entry.error}", stream)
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
