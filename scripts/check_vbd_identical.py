"""Bit-identity of the ``vbd`` integrator across code versions (the goldens do not cover it).

Runs every golden scene (``tests/golden_runs.py``) and the scripted session (push, cut,
neighbourhood and parameter change, reset) under ``vbd`` and records the sha256 of every output
the goldens record. Run once with the old checkout first on ``PYTHONPATH`` (``--save``), once
with this one (``--against``); prints the differing keys and exits 1 if any.

    PYTHONPATH=/path/to/old python scripts/check_vbd_identical.py --save vbd_old.npz
    PYTHONPATH=$PWD python scripts/check_vbd_identical.py --against vbd_old.npz
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))


def digests() -> dict:
    import golden_runs

    out = {}
    for name in golden_runs._scenes():
        for key, value in golden_runs.plain_run(name, "vbd").items():
            if key.endswith(".sha256"):
                out[f"{name}/{key}"] = value
    for key, value in golden_runs.scripted_run("vbd").items():
        if key.endswith(".sha256"):
            out[f"scripted/{key}"] = value
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    group = ap.add_mutually_exclusive_group(required=True)
    group.add_argument("--save", type=Path)
    group.add_argument("--against", type=Path)
    args = ap.parse_args()
    got = digests()
    if args.save:
        np.savez(args.save, **got)
        print(f"{len(got)} digests written to {args.save}")
        return 0
    ref = np.load(args.against)
    bad = sorted(k for k in ref.files if k not in got or not np.array_equal(ref[k], got[k]))
    print(f"{len(ref.files)} digests compared; differing: {bad or 'none'}")
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
