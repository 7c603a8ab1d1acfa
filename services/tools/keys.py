"""``t2h keys``: print the key-expression table (the one in docs/keys.md)."""
from __future__ import annotations

from t2h.schemas import keys


def main(argv: list[str] | None = None) -> int:
    print(keys.markdown_table(), end="")
    return 0
