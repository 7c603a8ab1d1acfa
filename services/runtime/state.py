"""State a service keeps on its own machine across restarts (a calibration, paired headsets).

One folder per machine and user: ``$XDG_STATE_HOME/t2h`` (``~/.local/state/t2h`` when unset). A
setting naming such a file takes ``"auto"`` (that folder, a file name of the service's choosing),
``""`` (keep nothing: memory only) or a path of its own. Files are written atomically (a temporary
file in the same folder, flushed, then renamed over the old one), so a process killed mid-write
leaves the previous version or the new one, never half of either.
"""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import Any

AUTO = "auto"


def state_dir() -> Path:
    """``$XDG_STATE_HOME/t2h``, or ``~/.local/state/t2h``."""
    base = os.environ.get("XDG_STATE_HOME") or os.path.join(os.path.expanduser("~"), ".local", "state")
    return Path(base) / "t2h"


def state_path(setting: str, default_name: str) -> Path | None:
    """The file a setting names: ``"auto"`` -> :func:`state_dir` / ``default_name``, ``""`` -> None."""
    if setting == "":
        return None
    if setting == AUTO:
        return state_dir() / default_name
    return Path(os.path.expanduser(setting))


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Replace ``path`` by ``data`` atomically (creates the folder)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise


def atomic_write_json(path: Path, obj: Any) -> None:
    atomic_write_bytes(path, json.dumps(obj, indent=1, sort_keys=True).encode("utf-8"))


def read_json(path: Path, max_bytes: int) -> Any:
    """The JSON in ``path``; ``ValueError`` if it is larger than ``max_bytes`` or not JSON,
    ``FileNotFoundError`` if there is none."""
    size = path.stat().st_size
    if size > max_bytes:
        raise ValueError(f"{path} is {size} bytes (more than {max_bytes})")
    try:
        return json.loads(path.read_bytes())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ValueError(f"{path} is not JSON: {exc}") from None
