"""User-facing errors: one line that names the file or value and the fix; the CLI exits with 2."""

from __future__ import annotations

from pathlib import Path


class SadgsError(Exception):
    """An error caused by the user's input or environment, reported as one line without a traceback."""

    exit_code = 2


def input_error(path: Path | str, problem: str, fix: str | None = None) -> SadgsError:
    """Build the standard one-line message: `<path>: <problem> (<fix>)`."""
    message = f"{path}: {problem}"
    if fix:
        message += f" ({fix})"
    return SadgsError(message)


def first_line(exc: BaseException, limit: int | None = None) -> str:
    """The first non-blank line of an exception's message (its type's name when it has none), cut to `limit`
    characters: what a one-line error quotes of a library's multi-line message."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    return (lines[0] if lines else type(exc).__name__)[:limit]
