"""T2H: tactile-to-haptic teleoperation on Zenoh.

One import namespace. The design's top-level folders are mapped into it by the build
(``pyproject.toml`` / ``setup.py``): ``schemas/`` is :mod:`t2h.schemas` (the contract),
``services/`` is :mod:`t2h.services` (the processes and the libraries they share) and ``bench/``
is :mod:`t2h.bench` (the benchmarks). ``python -m t2h`` is the ``t2h`` command.
"""
from __future__ import annotations

from importlib import metadata as _metadata

try:
    __version__ = _metadata.version("t2h")
except _metadata.PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0+unknown"
