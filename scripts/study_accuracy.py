"""The accuracy-versus-cost study and the largest-stable-step bisection (writes docs/study/).

Same code as ``softbody study``; run from the checkout::

    python scripts/study_accuracy.py            # full study into docs/study/ (a few minutes)
    python scripts/study_accuracy.py --quick --out /tmp/study
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from softbody_server.cli import main as cli_main

ROOT = Path(__file__).resolve().parent.parent


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="the CI-sized sweep")
    p.add_argument("--out", default=str(ROOT / "docs" / "study"), help="output folder")
    p.add_argument("--only", choices=("accuracy", "stability", "all"), default="all")
    args = p.parse_args(argv)
    cmd = ["study", args.only, "--out", args.out] + (["--quick"] if args.quick else [])
    return cli_main(cmd)


if __name__ == "__main__":
    sys.exit(main())
