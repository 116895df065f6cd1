"""Bit-identical trajectories: every bundled scene x integrator, and a scripted session (push,
cut, neighbourhood change, parameter change, reset), replayed against tests/golden/ (recorded by
scripts/record_golden.py on the code before the physics restructuring)."""

from __future__ import annotations

from pathlib import Path

import golden_runs
import numpy as np
import pytest

GOLDEN = Path(__file__).resolve().parent / "golden"
RUNS = golden_runs.runs()


@pytest.mark.parametrize("name", sorted(RUNS))
def test_golden_identical(name):
    path = GOLDEN / f"{name}.npz"
    assert path.is_file(), f"{path} missing: run scripts/record_golden.py"
    ref = np.load(path)
    if str(ref["cpu"]) != golden_runs.cpu_signature():
        pytest.skip("golden data recorded on another CPU (fastmath kernels): re-record there")
    got = RUNS[name]()
    assert set(got) == set(ref.files) - {"cpu"}
    for key, value in got.items():
        want = ref[key]
        assert value.dtype == want.dtype and value.shape == want.shape, key
        assert np.array_equal(value, want), f"{name}: {key} differs"
