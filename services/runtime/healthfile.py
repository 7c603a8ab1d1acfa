"""A file a process rewrites while it is healthy: the cheap container healthcheck.

``t2h health <service>`` opens a Zenoh session to look for the service's liveliness token: about
0.4 s of CPU, six containers every few seconds. Instead, with ``health_file`` set (compose sets
``T2H_HEALTH_FILE``), a service rewrites that file at every health tick while its loop thread is
alive and its session has a router, and the router rewrites it every second while its Zenoh
runtime answers. The container's healthcheck (deploy/healthcheck.sh) reads it without Python.

Format, two lines: ``<born> <time_s>`` for the check, then one JSON object (state, flags, uptime,
the router's id) for a person reading ``docker inspect``. ``born`` is the start time of PID 1 of
the writer's PID namespace (``/proc/1/stat``, clock ticks since boot): in a container, a new value
at every start of the container, so a restarted container is never healthy on its predecessor's
file, however young that file is. ``time_s`` is the wall time of the write [Unix s]. The file is
written atomically (temporary file, then rename) and removed at start and at a clean stop.
"""
from __future__ import annotations

import json
import os
import tempfile
import time
from typing import Any


def namespace_born(proc: str = "/proc") -> str:
    """The start time of PID 1 in this PID namespace (field 22 of ``/proc/1/stat``), "0" if unknown."""
    try:
        with open(os.path.join(proc, "1", "stat")) as f:
            text = f.read()
        return text.rsplit(")", 1)[1].split()[19]  # the fields after the command name start at field 3
    except (OSError, IndexError):
        return "0"


class HealthFile:
    """The file at ``path``; every method is a no-op for an empty path."""

    def __init__(self, path: str):
        self.path = path
        self.born = namespace_born() if path else "0"

    def __bool__(self) -> bool:
        return bool(self.path)

    def beat(self, record: dict[str, Any]) -> None:
        """Rewrite the file: ``born`` and the wall time, then ``record`` as JSON."""
        if not self.path:
            return
        now = time.time()
        data = f"{self.born} {now:.3f}\n{json.dumps({**record, 'time_s': round(now, 3)}, sort_keys=True, default=str)}\n"
        fd, tmp = tempfile.mkstemp(prefix=".health.", dir=os.path.dirname(os.path.abspath(self.path)))
        try:
            with os.fdopen(fd, "w") as f:
                f.write(data)
            os.replace(tmp, self.path)
        except BaseException:
            try:
                os.unlink(tmp)
            except OSError:
                pass
            raise

    def clear(self) -> None:
        """Remove the file (a process that is not running is not healthy)."""
        if not self.path:
            return
        try:
            os.unlink(self.path)
        except OSError:  # not there, or not ours to remove: nothing left to claim health
            pass
