"""The unit of work of `sadgs batch` and `sadgs bench synthetic`: a `Task` is `run_pipeline` of one capture into
one run folder (optionally only up to a stage, after a cheap step that makes its input); `run_task` is one
attempt at it (the body of a Ray task too), `task_complete` the test that skips it, and an `Executor` is where
it runs (`SequentialExecutor`: this process; `ray_executor.RayExecutor`: Ray tasks).
"""

from __future__ import annotations

import contextlib
import os
import socket
import time
import traceback
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Optional, Protocol

from sadgs.config import PipelineConfig
from sadgs.errors import SadgsError
from sadgs.run_folder import RunFolder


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
    if task.stop_after is not None:
        if task.stop_after not in names:
            return False  # the run refuses an unknown stage: running it reports why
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
