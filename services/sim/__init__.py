"""The simulated world, product code: the object between the fingers, as a process of its own.

The model (pure, read by the harness too): ``objects.py`` (the paper's nine objects), ``scene.py``
(Section V's set-up), ``physics.py`` (gels, grip, slip, drop). The ``t2h world`` process:
``config.py``, ``logic.py`` (its per-cycle rules), ``service.py`` (the wiring). ``press/`` is a
second, scripted process (``t2h press``). docs/world.md has the details.
"""
