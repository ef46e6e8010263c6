"""Where model files named without a folder are found: the working directory, else the weights folder.

The `paper` preset names its models by their release names (`sam:sam_vit_h_4b8939.pth`,
`qwen3-vl:Qwen3-VL-8B-Instruct`), so a user downloads them once into one folder and every run finds them.
The folder is `$SADGS_WEIGHTS`, else `~/.cache/sadgs/weights`. Nothing is ever downloaded.
"""

from __future__ import annotations

import os
from pathlib import Path

WEIGHTS_ENV = "SADGS_WEIGHTS"


def weights_dir() -> Path:
    """The weights folder: `$SADGS_WEIGHTS`, else `~/.cache/sadgs/weights`."""
    return Path(os.environ.get(WEIGHTS_ENV) or "~/.cache/sadgs/weights").expanduser()


def locate_weights(path: Path | str) -> Path:
    """An absolute path for a model file or folder: as given when it is absolute or exists from the working
    directory; else, for a relative path, inside the weights folder (where a missing file is then reported)."""
    given = Path(path).expanduser()
    if given.is_absolute() or given.exists():
        return given.resolve()
    return (weights_dir() / given).resolve()
