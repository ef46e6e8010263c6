"""`run_tasks`: the one runner of many run folders, on an executor (this process or Ray tasks), with retries,
one progress bar naming each running task's stage, and Ctrl-C handling.

A task is skipped when its run folder is complete for that config (the same test `sadgs run` uses to skip
stages). A task whose run raises anything but a user error (`SadgsError`: the same input fails the same
way) or whose worker dies is retried `--retries` times; the retry continues the run folder, so stages resume
from their checkpoints. Ctrl-C stops every task (their stages stay resumable) and a rerun continues.
"""

from __future__ import annotations

import contextlib
import sys
import threading
import time
from typing import Any, Callable, Optional, TextIO

from sadgs.errors import SadgsError
from sadgs.pipeline.batch_summary import scene_record
from sadgs.pipeline.tasks import Executor, Job, SequentialExecutor, Task, task_complete
from sadgs.run_folder import RunFolder

REFRESH_S = 1.0
"""How often the progress bar re-reads the running tasks' manifests for their current stage."""


def say(message: str, stream: Optional[TextIO] = None, prefix: str = "sadgs batch") -> None:
    print(f"{prefix}: {message}", file=stream or sys.stderr, flush=True)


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
                from sadgs.pipeline.ray_executor import RayExecutor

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
            say(f"{task.name}: complete, skipped", stream, desc)
            continue
        executor = executors.get()  # an executor that cannot open (say, an unreachable Ray address) stops the run
        try:
            queue.append(Job(executor.place(task), 1, 0.0))
            records[task.name] = scene_record("pending", run=task.root)
        except SadgsError as exc:
            records[task.name] = scene_record("failed", error=str(exc))
            say(f"{task.name}: failed: {exc}", stream, desc)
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
