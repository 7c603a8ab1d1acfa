"""The harness: programs that start and drive the services (they are not services themselves).

``up.py`` (``t2h up``: every service as its own process), ``demo.py`` (``t2h demo``),
``experiment/`` (``t2h experiment``: the paper's Section V protocol), ``sim_operator/`` (``t2h
sim-operator``: a simulated person holding the controller, one process per run). They start
processes through the runtime launcher, listen through runtime Collectors and read the services'
pure modules only (never another process's ``service.py``).
"""
