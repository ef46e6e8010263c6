"""Where a measurement was made: the sadgs commit, the machine and the command, for results pages.

A results page (docs/results/*.md) is written from a benchmark's JSON, and these fields at its top are what a
reader needs to reproduce or distrust a number: the commit (with `+changes` when the checkout had uncommitted
edits), the CPU model, its cores and the 1-minute load when the measurement started and ended.
"""

from __future__ import annotations

import os
import platform
import shlex
import subprocess
import sys
from pathlib import Path
from typing import Any

SOURCE = Path(__file__).resolve().parent


def source_commit() -> str | None:
    """The short commit of the git checkout sadgs runs from (`+changes` if it has uncommitted edits), or None for
    an installed wheel."""
    def git(*args: str) -> str | None:
        try:
            done = subprocess.run(["git", *args], cwd=SOURCE, capture_output=True, text=True, timeout=30)
        except (OSError, subprocess.TimeoutExpired):
            return None
        return done.stdout.strip() if done.returncode == 0 else None

    commit = git("rev-parse", "--short", "HEAD")
    if commit is None:
        return None
    changed = git("status", "--porcelain", "--untracked-files=no", "--", str(SOURCE))
    return f"{commit}+changes" if changed else commit


def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo on Linux, else what `platform` says)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def machine() -> dict[str, Any]:
    """CPU model, logical cores and the 1-minute load now."""
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else None
    return {"cpu": cpu_model(), "cores": os.cpu_count(), "load_1min": None if load is None else round(load, 2)}


def command_line() -> str:
    """The command this process runs, as a user would type it (`sadgs ...` for the installed command)."""
    program = Path(sys.argv[0]).name
    return shlex.join(["sadgs" if program in ("sadgs", "__main__.py") else program, *sys.argv[1:]])
