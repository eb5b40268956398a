"""fang2020-mixed-measurements Fig. 4 and eq. (43)."""


import json

import numpy as np
from known_answers import PROBLEMS
from numpy.testing import assert_allclose

from optloc import load_problem, localize
from optloc.constraints import ConstraintBatch
from optloc.system import ConstraintSystem

# Derived by hand from the three printed constraints (see problems/make_problems.py):
# free-part weights c1 = [-2/3, 0, 0], c2 = [5/2, -3/2, 0], c3 = [-7/8, 1, -1/2].
TRUE_KFF = np.array(
    [[4 / 9 + 25 / 4 + 49 / 64, -15 / 4 - 7 / 8, 7 / 16],
     [-15 / 4 - 7 / 8, 9 / 4 + 1, -1 / 2],
     [7 / 16, -1 / 2, 1 / 4]]
)
# anchor columns a1..a4; c1 = [0, -1, 2/3, 1], c2 = [0, 0, -1, 0], c3 = [3/4, 0, 0, -3/8]
TRUE_KFA = np.array(
    [[-7 / 8 * 3 / 4, 2 / 3, -4 / 9 - 5 / 2, -2 / 3 + 21 / 64],
     [3 / 4, 0, 3 / 2, -3 / 8],
     [-3 / 8, 0, 0, 3 / 16]]
)
# The matrices printed in (43); the paper also writes "(x) I_4" for M_fa (a slip: I_3).
PRINTED_KFF = np.array([[1413 / 311, -61 / 24, 7 / 16], [-61 / 24, 2, -1 / 2], [7 / 16, -1 / 2, 1 / 4]])
PRINTED_KFA = np.array([[-21 / 32, 3 / 2, -19 / 9, -75 / 64], [3 / 4, 0, 2 / 3, -3 / 8], [-3 / 8, 0, 0, 3 / 16]])


def _load():
    return load_problem(PROBLEMS / "fang2020_fig4.json")


def test_exact_recovery():
    prob = _load()
    loc = localize(prob)
    net = prob.network
    assert_allclose(loc.solution.positions[net.free], net.positions[net.free], atol=1e-12)


def _raw_system(prob):
    """The printed constraints with the paper's own weights: the file reader rescales each constraint to a
    largest weight in [0.5, 1) (a constraint means the same at any scale), the paper's matrices do not."""
    raw = json.loads((PROBLEMS / "fang2020_fig4.json").read_text())["constraints"]
    net = prob.network
    batches = [ConstraintBatch([[net.index(v) for v in c["nodes"]]], weights=[c["weights"]]) for c in raw]
    return ConstraintSystem(batches, net.n, labels=net.labels)


def test_matrices_match_derivation():
    prob = _load()
    part = _raw_system(prob).partition(prob.network.anchors)
    assert_allclose(part.K_ff.toarray(), TRUE_KFF, atol=1e-12)
    assert_allclose(part.K_fa.toarray(), TRUE_KFA, atol=1e-12)
    assert_allclose(part.M_ff.toarray(), np.kron(TRUE_KFF, np.eye(3)), atol=1e-12)


def test_the_reader_rescales_each_constraint_by_a_power_of_two():
    raw = json.loads((PROBLEMS / "fang2020_fig4.json").read_text())["constraints"]
    read = [c for b in _load().constraints for c in b]
    assert len(read) == len(raw) == 3
    for c_raw, c_read in zip(raw, read):
        w_raw, w_read = np.array(c_raw["weights"]), c_read.blocks[:, 0, 0]
        nz = w_raw != 0
        ratio = w_raw[nz] / w_read[nz]
        assert np.all(ratio == ratio[0]) and np.log2(ratio[0]) == round(np.log2(ratio[0]))
        assert 0.5 <= np.abs(w_read).max() < 1


def test_printed_matrices_disagree():
    # Printed (43) vs the constraints it is built from: M_ff entries (1,1),
    # (1,2)=(2,1), (2,2) are wrong (1413/311, -61/24, 2 instead of 4297/576,
    # -37/8, 13/4); M_fa entries (1,2), (1,3), (1,4), (2,3) are wrong (3/2,
    # -19/9, -75/64, 2/3 instead of 2/3, -53/18, -65/192, 3/2).  The printed
    # pair seems to come from differently scaled constraints and rounded
    # fractions: it reproduces p_f only to about 2e-4, not exactly.
    diff_ff = ~np.isclose(PRINTED_KFF, TRUE_KFF)
    diff_fa = ~np.isclose(PRINTED_KFA, TRUE_KFA)
    assert sorted(map(tuple, np.argwhere(diff_ff))) == [(0, 0), (0, 1), (1, 0), (1, 1)]
    assert sorted(map(tuple, np.argwhere(diff_fa))) == [(0, 1), (0, 2), (0, 3), (1, 2)]
    net = _load().network
    pa = net.positions[net.anchors]
    pf_printed = -np.linalg.solve(PRINTED_KFF, PRINTED_KFA @ pa)
    err = np.abs(pf_printed - net.positions[net.free]).max()
    assert 1e-6 < err < 1e-3
    pf_true = -np.linalg.solve(TRUE_KFF, TRUE_KFA @ pa)
    assert_allclose(pf_true, net.positions[net.free], atol=1e-12)
