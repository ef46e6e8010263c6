"""The tasks of `sadgs batch --ray` and `sadgs bench synthetic --ray` as Ray tasks: one per attempt, a fresh
worker process each.

`ray` (the `cluster` extra) is imported only here. `--ray local` starts Ray on this machine with its CPU
count; `auto` and an ADDRESS join an existing cluster, whose nodes must see the data and DIR at the same
paths (a shared file system) and have sadgs installed. A task whose runtime resolves to CUDA asks for one
GPU (`num_gpus=1`; Ray shows the task that GPU as `cuda`), any other task `--cpus-per-scene` (bench: `--cpus-per-task`) cores and runs
torch on that many threads. `max_calls=1`: every attempt gets a new process, so a task's GPU memory is
freed when it ends. A task that asks for a GPU on a cluster with none, or more cores than its largest node
has, is reported instead of waiting forever. Ray's own task retries are off: the batch counts attempts.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import sys
from typing import Any

from sadgs.errors import SadgsError, first_line
from sadgs.pipeline.tasks import Job, Task, run_task


CONNECT_TIMEOUT_S = 10.0
"""How long a cluster ADDRESS may take to accept a TCP connection (Ray itself waits minutes on a dead one)."""


def check_reachable(address: str) -> None:
    """A `host:port` or `ray://host:port` that accepts no connection is a one-line error, not a long hang."""
    import socket

    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not sep or not port.isdigit():
        raise SadgsError(f"--ray {address}: not local, auto or a cluster address HOST:PORT (ray://HOST:PORT for Ray Client)")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=CONNECT_TIMEOUT_S).close()
    except OSError as exc:
        raise SadgsError(f"--ray {address}: nothing answers there ({exc.strerror or exc}) (start the cluster with "
                         "`ray start --head` and pass its address, or use --ray local)") from None


class RayExecutor:
    parallel = True

    def __init__(self, address: str, cpus_per_scene: int, cpus_flag: str = "--cpus-per-scene") -> None:
        try:
            import ray
        except ImportError:
            raise SadgsError("--ray: Ray is not installed (pip install 'sadgs[cluster]')") from None
        self.ray = ray
        self.cpus = cpus_per_scene
        self.owns_cluster = address == "local"
        options: dict[str, Any] = dict(include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING)
        try:
            if self.owns_cluster:
                ray.init(num_cpus=os.cpu_count(), **options)
            else:
                if address != "auto":
                    check_reachable(address)
                ray.init(address=address, **options)
        except SadgsError:
            raise
        except Exception as exc:  # Ray raises ConnectionError, ValueError, RuntimeError or TimeoutError here
            raise SadgsError(f"--ray {address}: could not {'start Ray' if self.owns_cluster else 'join a Ray cluster'} "
                             f"({first_line(exc)}) (start a cluster with `ray start --head` and pass its address, "
                             "or use --ray local)") from None
        nodes = [n for n in ray.nodes() if n.get("Alive")]
        self.largest_cpus = max((n.get("Resources", {}).get("CPU", 0.0) for n in nodes), default=0.0)
        self.gpus = ray.cluster_resources().get("GPU", 0.0)
        where = "started on this machine" if self.owns_cluster else f"joined at {address}"
        print(f"sadgs: Ray {where}: {len(nodes)} node{'s' if len(nodes) != 1 else ''}, "
              f"{ray.cluster_resources().get('CPU', 0.0):g} CPUs, {self.gpus:g} GPUs", file=sys.stderr, flush=True)
        if cpus_per_scene > self.largest_cpus:
            self.close()
            raise SadgsError(f"{cpus_flag} {cpus_per_scene}: the largest node of the Ray cluster has "
                             f"{self.largest_cpus:g} CPUs (lower {cpus_flag})")
        self.task = ray.remote(max_calls=1)(run_task)
        self.refs: dict[Any, Job] = {}

    def place(self, task: Task) -> Task:
        runtime = task.cfg.runtime
        if runtime.device.startswith("cuda:"):
            raise SadgsError(f"{task.where}: runtime.device {runtime.device}: under Ray each task gets its own GPU, "
                             "which it sees as `cuda` (set runtime.device to cuda or auto)")
        wants_gpu = runtime.device == "cuda" or (runtime.device == "auto" and self.gpus > 0)
        if wants_gpu and self.gpus == 0:
            raise SadgsError(f"{task.where}: runtime.device {runtime.device} needs a GPU and the Ray cluster has none "
                             "(add a GPU node, or set runtime.device: cpu)")
        pinned = dataclasses.replace(runtime, device="cuda" if wants_gpu else "cpu", threads=self.cpus)
        return dataclasses.replace(task, cfg=dataclasses.replace(task.cfg, runtime=pinned))

    def start(self, job: Job) -> None:
        gpus = 1 if job.task.cfg.runtime.device == "cuda" else 0
        ref = self.task.options(num_cpus=self.cpus, num_gpus=gpus, max_retries=0,
                                name=f"sadgs {job.task.name}").remote(job.task, job.attempt)
        self.refs[ref] = job

    def wait(self, timeout: float) -> list[tuple[Job, dict[str, Any]]]:
        if not self.refs:
            return []
        ready, _ = self.ray.wait(list(self.refs), num_returns=len(self.refs), timeout=timeout)
        finished = []
        for ref in ready:
            job = self.refs.pop(ref)
            try:
                result = self.ray.get(ref)
            except self.ray.exceptions.RayError as exc:  # the worker died (killed, out of memory, node lost)
                result = {"status": "failed", "retry": True,
                          "error": f"its Ray worker died ({type(exc).__name__}: {first_line(exc)})"}
            finished.append((job, result))
        return finished

    def cancel(self) -> None:
        for ref in list(self.refs):
            self.ray.cancel(ref, force=True)
        self.refs.clear()

    def close(self) -> None:
        if self.ray.is_initialized():
            self.ray.shutdown()
