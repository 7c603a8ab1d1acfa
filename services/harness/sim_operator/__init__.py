"""``t2h sim-operator``: the experiment's simulated operators (``config.py``, ``logic.py``, ``service.py``)."""
