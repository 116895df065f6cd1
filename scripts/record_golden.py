"""Record the golden trajectories (tests/golden_runs.py) into tests/golden/<run>.npz.

Run it on the code whose results the restructuring must keep:
``python scripts/record_golden.py`` (all runs) or ``python scripts/record_golden.py NAME...``.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))
sys.path.insert(0, str(ROOT))

import golden_runs  # noqa: E402

OUT = ROOT / "tests" / "golden"


def main(names: list[str]) -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    table = golden_runs.runs()
    for name in names or list(table):
        t0 = time.perf_counter()
        data = table[name]()
        data["cpu"] = np.array(golden_runs.cpu_signature())
        np.savez_compressed(OUT / f"{name}.npz", **data)
        print(f"{name}: {len(data)} arrays, {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main(sys.argv[1:])
