"""The training loop that both the geometry and the semantic stage run: progress, timing, the checkpoint
cadence, `on_step` and Ctrl-C, with every checkpoint taken between two iterations.

An iteration changes several things that must move together (the view order, Adam's moments, GSFL's rows and
EMA sums, the step counter); a checkpoint written from inside one would resume to another run. So the first
Ctrl-C only asks the loop to stop: the iteration it lands in finishes, the loop writes a checkpoint of that
consistent state and raises KeyboardInterrupt. A second Ctrl-C stops at once, without a checkpoint (the last
one written stays valid).
"""

from __future__ import annotations

import signal
import threading
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Callable, Iterator, Optional, Protocol

from tqdm import tqdm

StepHook = Callable[[int], None]
"""Called after each completed iteration with the number of iterations done; raising KeyboardInterrupt
there stops the run exactly as Ctrl-C does (a checkpoint of that state is written)."""


class Trainable(Protocol):
    """What the loop drives: a trainer that runs one iteration at a time and can checkpoint itself."""

    step: int
    """Iterations done; `iteration()` runs iteration `step` and adds one."""
    train_seconds: float
    """Seconds spent in `iteration()` so far (the loop adds to it; a checkpoint keeps it)."""

    def iteration(self) -> None: ...

    def postfix(self) -> dict[str, str]:
        """The key figures shown on the progress bar after an iteration."""
        ...

    def save_checkpoint(self, path: Path) -> None: ...


class InterruptRequest:
    """Turns the first Ctrl-C into a request honoured between iterations; a second one stops at once."""

    def __init__(self) -> None:
        self.requested = False

    @contextmanager
    def installed(self) -> Iterator[None]:
        if threading.current_thread() is not threading.main_thread():  # signals reach the main thread only
            yield
            return

        def handler(signum: int, frame: Any) -> None:
            if self.requested:
                raise KeyboardInterrupt
            self.requested = True
            tqdm.write("interrupt: finishing this iteration and writing a checkpoint (Ctrl-C again to quit now)")

        previous = signal.signal(signal.SIGINT, handler)
        try:
            yield
        finally:
            signal.signal(signal.SIGINT, previous)


def run_training(trainer: Trainable, *, desc: str, total: int, checkpoint_path: Optional[Path] = None,
                 checkpoint_every: int = 0, on_step: Optional[StepHook] = None, progress: bool = True) -> None:
    """Run `trainer` from its `step` up to `total` iterations, writing a checkpoint every `checkpoint_every`
    iterations (not at the end: the caller writes its final outputs). On Ctrl-C, or KeyboardInterrupt from
    `on_step`, write a checkpoint of the last completed iteration and re-raise KeyboardInterrupt."""
    interrupt = InterruptRequest()
    bar = tqdm(total=total, initial=trainer.step, desc=desc, disable=not progress, dynamic_ncols=True, mininterval=0.5)
    try:
        with interrupt.installed():
            while trainer.step < total:
                started = time.perf_counter()
                trainer.iteration()
                trainer.train_seconds += time.perf_counter() - started
                bar.set_postfix(trainer.postfix(), refresh=False)
                bar.update(1)
                try:
                    if on_step is not None:
                        on_step(trainer.step)
                except KeyboardInterrupt:
                    interrupt.requested = True
                if interrupt.requested:
                    if checkpoint_path is not None:
                        trainer.save_checkpoint(checkpoint_path)
                        tqdm.write(f"checkpoint at iteration {trainer.step} written to {checkpoint_path}; "
                                   "continue with --resume")
                    raise KeyboardInterrupt
                if checkpoint_path is not None and checkpoint_every > 0 and trainer.step % checkpoint_every == 0 \
                        and trainer.step < total:
                    trainer.save_checkpoint(checkpoint_path)
    finally:
        bar.close()
