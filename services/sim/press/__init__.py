"""``t2h press``: a scripted press-and-release on the simulated gels (a second process of the world's folder).

``config.py`` (table ``[press]``), ``logic.py`` (the depth profile over time, pure), ``service.py``
(the Zenoh wiring). The ``t2h`` command table names this package: :func:`main` starts the process.
"""
from __future__ import annotations


def main(argv: list[str] | None = None) -> int:
    from .service import main as run  # the wiring (and Zenoh) only when the process is started

    return run(argv)
