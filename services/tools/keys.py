"""``t2h keys``: print the key-expression table (the one in docs/keys.md)."""
from __future__ import annotations

import argparse

from t2h.schemas import keys


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="t2h keys", description="Print every Zenoh key of T2H (key, payload, owner, "
                                "QoS, note) as the Markdown table of docs/keys.md.")
    p.parse_args(argv)
    print(keys.markdown_table(), end="")
    return 0
