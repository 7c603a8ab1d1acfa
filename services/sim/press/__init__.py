"""``t2h press``: a scripted press-and-release on the simulated gels (a second process of the world's folder).

``config.py`` (table ``[press]``), ``logic.py`` (the depth profile over time, pure), ``service.py``
(the Zenoh wiring).
"""
