"""``python -m t2h``: the ``t2h`` command (how every child process is started)."""
import sys

from t2h.services.cli import main

if __name__ == "__main__":
    sys.exit(main())
