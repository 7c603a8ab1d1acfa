"""``python -m t2h``: the ``t2h`` command (how every child process is started)."""
from t2h.services.cli import run

if __name__ == "__main__":
    run()
