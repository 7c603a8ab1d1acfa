"""A file a process rewrites while it is healthy: the cheap container healthcheck.

``t2h health <service>`` opens a Zenoh session to look for the service's liveliness token: about
0.4 s of CPU, six containers every few seconds. Instead, with ``health_file`` set (compose sets
``T2H_HEALTH_FILE``), a service rewrites that file at every health tick while its loop thread is
alive and its session has a router, and the router rewrites it every second while its Zenoh
runtime answers. The container's healthcheck (deploy/healthcheck.sh) only reads the file's age.

The file holds one JSON object (state, flags, uptime, the router's id) for a person reading
``docker inspect``; the checks use its modification time. It is written atomically (temporary
file, then rename), so a reader never sees half of it, and removed at start and at a clean stop,
so a restarted container is not healthy on its predecessor's file.
"""
from __future__ import annotations

import json
import os
import tempfile
import time
from typing import Any


class HealthFile:
    """The file at ``path``; every method is a no-op for an empty path."""

    def __init__(self, path: str):
        self.path = path

    def __bool__(self) -> bool:
        return bool(self.path)

    def beat(self, record: dict[str, Any]) -> None:
        """Rewrite the file with ``record`` plus the wall time (``time_s``, Unix seconds)."""
        if not self.path:
            return
        folder = os.path.dirname(os.path.abspath(self.path))
        data = json.dumps({**record, "time_s": round(time.time(), 3)}, sort_keys=True, default=str)
        fd, tmp = tempfile.mkstemp(prefix=".health.", dir=folder)
        try:
            with os.fdopen(fd, "w") as f:
                f.write(data + "\n")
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
