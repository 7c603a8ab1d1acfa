"""T2H: tactile-to-haptic teleoperation on Zenoh.

One import namespace. The design's top-level folders are mapped into it by the build
(``pyproject.toml``): ``schemas/`` is :mod:`t2h.schemas` (the contract), ``services/`` is
:mod:`t2h.services` (the processes and the libraries they share) and ``bench/`` is
:mod:`t2h.bench` (the benchmarks). ``python -m t2h`` is the ``t2h`` command.
"""
from __future__ import annotations


def __getattr__(name: str):
    # ``__version__`` is read from the installed metadata only when asked for: every child process
    # imports this package, and importlib.metadata costs ~0.1 s of start-up.
    if name == "__version__":
        from importlib import metadata

        try:
            return metadata.version("t2h")
        except metadata.PackageNotFoundError:  # a source tree that was never installed
            return "0+unknown"
    raise AttributeError(f"module 't2h' has no attribute {name!r}")
