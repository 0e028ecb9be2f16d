"""Paper mode stays as it was: the reproduction is the regression test.

``test/data/paper_golden.npz`` holds the sub-step D traces and the torques of
the paper-faithful controller (modes ``paper`` and ``none``) on the paper's
scenarios and ``straight_90``, written by ``test/data/make_paper_golden.py``
from the code that first reproduced the paper.  Every later change must
leave them unchanged.  The tolerance, 1e-12, is far below what any change to
the QP or the geometry gives (such changes move D by 1e-7 or more) and only
absorbs last-bit differences a different BLAS kernel could make; on the
machine that wrote the file the difference is exactly 0.
"""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).with_name("data")
_spec = importlib.util.spec_from_file_location(
    "make_paper_golden", DATA / "make_paper_golden.py")
golden = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(golden)

TOL = 1e-12


@pytest.fixture(scope="module")
def stored():
    with np.load(DATA / "paper_golden.npz") as f:
        return {k: f[k] for k in f.files}


@pytest.mark.slow
@pytest.mark.parametrize("scenario,band,mode", list(golden.golden_runs()))
def test_paper_faithful_modes_unchanged(stored, scenario, band, mode):
    from carry_follower.params import paper_faithful_overrides
    d, u = golden.run(scenario, band, mode, paper_faithful_overrides())
    d0 = stored[golden.key(scenario, band, mode, "d_sub")]
    u0 = stored[golden.key(scenario, band, mode, "torque")]
    assert d.shape == d0.shape and u.shape == u0.shape
    assert np.max(np.abs(d - d0)) <= TOL
    assert np.max(np.abs(u - u0)) <= TOL
