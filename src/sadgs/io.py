"""Atomic file writes: a reader never sees a half-written output as if it were final."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator


@contextmanager
def atomic_path(path: Path | str) -> Iterator[Path]:
    """Yield a temporary path next to `path`; rename it onto `path` only if the block succeeds."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + path.suffix, dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        os.replace(tmp, path)
    except OSError as exc:  # a full disk, a quota, a file-size limit, a read-only folder; numpy's short writes
        from sadgs.errors import input_error

        reason = exc.strerror or str(exc) or type(exc).__name__
        raise input_error(path, f"could not be written ({reason})",
                          "free disk space or pass another --out; nothing unfinished is marked complete") from None
    finally:
        if tmp.exists():
            tmp.unlink()


@contextmanager
def atomic_folder(path: Path | str) -> Iterator[Path]:
    """Yield a new empty folder next to `path`; if the block succeeds it takes the place of `path` (a folder
    already there is moved aside first and removed after), else it is removed: a reader sees the old folder or
    the whole new one, never a half-made one."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    work.chmod(0o755)  # mkdtemp's 0700 would make the folder private unlike its neighbours
    try:
        yield work
        if path.exists():
            old = work.with_name(work.name + ".old")
            os.replace(path, old)
            os.replace(work, path)
            shutil.rmtree(old)
        else:
            os.replace(work, path)
    finally:
        if work.exists():
            shutil.rmtree(work)


def write_bytes(path: Path | str, data: bytes) -> None:
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


def write_text(path: Path | str, text: str) -> None:
    write_bytes(path, text.encode("utf-8"))


def write_json(path: Path | str, obj: Any) -> None:
    write_text(path, json.dumps(obj, indent=2, sort_keys=False, default=_json_default) + "\n")


def read_json(path: Path | str) -> Any:
    """Read JSON, turning a missing or corrupt file into a one-line SadgsError."""
    from sadgs.errors import input_error

    path = Path(path)
    if not path.is_file():
        raise input_error(path, "file not found")
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise input_error(path, f"not valid JSON ({exc})", "fix or regenerate the file") from None


def read_yaml(path: Path | str, kind: str, missing_fix: str) -> Any:
    """Parse a user's YAML file (a scene spec, a batch manifest); a missing or unparsable file is a one-line
    SadgsError naming it."""
    import yaml

    from sadgs.errors import input_error

    path = Path(path)
    if not path.is_file():
        raise input_error(path, f"{kind} not found", missing_fix)
    try:
        return yaml.safe_load(path.read_text(encoding="utf-8"))
    except (yaml.YAMLError, UnicodeDecodeError) as exc:
        problem = str(exc).replace("\n", " ")
        raise input_error(path, f"not valid YAML ({problem})", f"fix the {kind}") from None


def write_figure(path: Path | str, fig: Any, dpi: float | None = None) -> None:
    """Save a matplotlib figure as a PNG (atomically) and close it; `dpi` None keeps the figure's own."""
    import matplotlib.pyplot as plt

    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    plt.close(fig)


def _json_default(obj: Any) -> Any:
    if isinstance(obj, Path):
        return str(obj)
    if hasattr(obj, "tolist"):
        return obj.tolist()
    raise TypeError(f"cannot serialise {type(obj).__name__} to JSON")
