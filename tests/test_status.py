"""The one status vocabulary of every solver (spinestab.status)."""

from __future__ import annotations

import numpy as np
import pytest

import spinestab
import spinestab.optimize
from spinestab.optimize import lmi, qp, static
from spinestab.optimize.lmi import solve_lmi_qp
from spinestab.optimize.qp import solve_box_qp
from spinestab.status import STATUS_DTYPE, Status

OK = {Status.OPTIMAL, Status.FEASIBLE, Status.LOCAL}


def test_numbering_is_unique_and_fits_the_dtype():
    values = [int(s) for s in Status]
    assert len(set(values)) == len(values) == 6
    info = np.iinfo(STATUS_DTYPE)
    assert all(info.min <= v <= info.max for v in values)
    assert Status.OPTIMAL == 0  # "0 is success", as before for every solver


@pytest.mark.parametrize("status", list(Status), ids=lambda s: s.name)
def test_every_status_has_a_one_line_message_and_ok(status):
    assert isinstance(status.message, str) and status.message
    assert "\n" not in status.message
    assert status.ok is (status in OK)


def test_messages_are_distinct():
    assert len({s.message for s in Status}) == len(Status)


def test_ok_mask_is_vectorised_and_keeps_the_shape():
    codes = np.array([[int(s) for s in Status]] * 2, dtype=STATUS_DTYPE)
    mask = Status.ok_mask(codes)
    assert mask.shape == codes.shape and mask.dtype == bool
    np.testing.assert_array_equal(mask[0], [Status(int(c)).ok for c in codes[0]])
    assert Status.ok_mask(np.array([], dtype=STATUS_DTYPE)).shape == (0,)


def test_counts_name_every_status():
    codes = np.array([Status.OPTIMAL, Status.OPTIMAL, Status.INFEASIBLE], dtype=STATUS_DTYPE)
    assert Status.counts(codes) == {
        "OPTIMAL": 2,
        "LOCAL": 0,
        "INFEASIBLE": 1,
        "EQUALITY_INFEASIBLE": 0,
        "NOT_CONVERGED": 0,
        "FEASIBLE": 0,
    }


def test_one_vocabulary_is_exported_and_the_old_ones_are_gone():
    assert spinestab.Status is Status and "Status" in spinestab.__all__
    assert spinestab.optimize.Status is Status
    for module, name in ((qp, "QPStatus"), (lmi, "LMIQPStatus"), (static, "StableStatus")):
        assert not hasattr(module, name)


def _frames(rng, n, m=12):
    """Frames with a positive moment arm per muscle on each axis side, and a stiffness
    S(a) = S0 + sum_i a_i S_i whose best margin is finite."""
    A = rng.uniform(-20.0, 20.0, (n, 3, m))
    b = 0.2 * np.einsum("njm,m->nj", A, rng.uniform(0.0, 1.0, m))
    S0 = np.broadcast_to(-100.0 * np.eye(3), (n, 3, 3)).copy()
    B = rng.normal(size=(n, m, 3, 3))
    S = 10.0 * (B + np.swapaxes(B, -1, -2))
    return A, b, S0, S


def test_plain_and_constrained_infeasible_frames_report_the_same_status():
    rng = np.random.default_rng(5)
    A, b, S0, S = _frames(rng, 2)
    plain = solve_box_qp(A, np.stack([100.0 * b[0], b[1]]))  # frame 0 beyond capacity
    constrained = solve_lmi_qp(A, b, S0, S, margin=1e6)  # margin beyond reach everywhere
    assert plain.status[0] == Status.INFEASIBLE and plain.status[1] == Status.OPTIMAL
    assert np.all(constrained.status == Status.INFEASIBLE)
    assert int(plain.status[0]) == int(constrained.status[0]) == Status.INFEASIBLE.value
    for res in (plain, constrained):
        assert res.status.dtype == STATUS_DTYPE
    np.testing.assert_array_equal(Status.ok_mask(plain.status), [False, True])
    assert not Status.ok_mask(constrained.status).any()
