"""Rewrite the README's parameter table from the schema (``params.markdown_table``).

    python scripts/params_table.py

``tests/test_params.py`` fails while the README's table and the schema differ.
"""

from __future__ import annotations

from pathlib import Path

from softbody_server import params

README = Path(__file__).resolve().parent.parent / "README.md"
START, END = "<!-- params table -->\n", "\n<!-- /params table -->"


def main() -> None:
    text = README.read_text(encoding="utf-8")
    head, rest = text.split(START, 1)
    _, tail = rest.split(END, 1)
    README.write_text(head + START + params.markdown_table() + END + tail, encoding="utf-8")


if __name__ == "__main__":
    main()
