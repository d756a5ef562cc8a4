"""Paper Case 1 without the stability constraint, on the bundled model: bands, not goldens.

The anatomy differs from the paper's (Christophy 2012 lines, not the paper's ref. [7]), so
the checks are the paper's qualitative findings (§III) and the inverse-dynamics numbers
that follow from the paper's task alone (NOTES §4 with J_flexion = 5.3 kg m^2).
"""

from __future__ import annotations

import numpy as np
import pytest

import spinestab as ss
from spinestab.status import Status

RATE_HZ = 1000.0
#: One sample at 1 kHz: peak times are read off the sampled curve.
TIME_TOL_S = 2e-3
#: NOTES §4 gives the moments to 0.1 N m.
MOMENT_TOL_NM = 0.15
#: The source's left fascicles are rounded to 10 um, so the left/right mirror is exact only
#: to that: activations differ by up to ~3e-4 (near saturation) and the lateral shear is ~0.01 N.
MIRROR_ACTIVATION_TOL = 1e-3
LATERAL_SHEAR_TOL_N = 1.0


@pytest.fixture(scope="module")
def case1():
    model = ss.load_model()
    task = ss.point_to_point(
        [0, 0, 0], ss.from_clinical_deg([60, 0, 0]), duration=1.0, rate_hz=RATE_HZ
    )
    return model, ss.static_optimization(model, task)


def test_feasible_at_every_frame(case1):
    _, so = case1
    assert np.all(so.status == Status.OPTIMAL), so.report()
    assert np.abs(so.muscle_moment - so.frames.required_moment_T).max() < 1e-8


def test_net_moment_peaks_match_the_task(case1):
    _, so = case1
    t = so.motion.time
    flexion = ss.moment_to_clinical(so.frames.required_moment_T)[:, 2]
    assert flexion.max() == pytest.approx(27.0, abs=MOMENT_TOL_NM)
    assert t[flexion.argmax()] == pytest.approx(0.19, abs=TIME_TOL_S)
    assert -flexion.min() == pytest.approx(136.0, abs=MOMENT_TOL_NM)
    assert t[flexion.argmin()] == pytest.approx(0.79, abs=TIME_TOL_S)
    assert -flexion[-1] == pytest.approx(106.1, abs=MOMENT_TOL_NM)


def test_flexors_accelerate_and_extensors_brake(case1):
    """Paper §III: flexors (RA, EO) active early and silent in the deceleration phase."""
    model, so = case1
    groups = np.array(model.muscles.groups)
    t = so.motion.time
    accel, decel = (t > 0.05) & (t < 0.3), t > 0.6
    for g in ("RA", "EO"):
        assert so.activation[accel][:, groups == g].max() > 0.05
        assert so.activation[decel][:, groups == g].max() == 0.0
    for g in ("LT", "IL"):
        assert so.activation[accel][:, groups == g].max() < 0.02
        assert so.activation[decel][:, groups == g].max() > 0.5


def test_passive_share_grows_to_a_large_fraction_at_the_end(case1):
    """Paper Fig. 4c: passive force low at the start, about 60 % of the total at the end."""
    _, so = case1
    share = so.passive_force.sum(axis=1) / so.force.sum(axis=1)
    assert share[200] < 0.2
    assert 0.35 < share[-1] < 0.7


def test_compression_peaks_in_the_braking_phase(case1):
    """Paper: compression peaks near 0.8 s at about 4000 N; shear of the order of 200 N."""
    _, so = case1
    t = so.motion.time
    c = so.joint_load.compression
    assert c[0] == pytest.approx(ss.load_model().body.mass * 9.81 + so.force[0].sum(), rel=0.05)
    assert 0.7 < t[c.argmax()] < 0.9
    assert 3000.0 < c.max() < 6000.0
    assert np.abs(so.joint_load.shear_anterior).max() < 500.0
    # Symmetric sagittal task: no lateral shear.
    assert np.abs(so.joint_load.shear_right).max() < LATERAL_SHEAR_TOL_N


def test_left_and_right_activations_are_equal_in_the_symmetric_task(case1):
    model, so = case1
    names = model.muscles.names
    for i, name in enumerate(names):
        if name.endswith("_r"):
            j = model.muscle_index(name[:-2] + "_l")
            np.testing.assert_allclose(
                so.activation[:, i], so.activation[:, j], atol=MIRROR_ACTIVATION_TOL
            )


#: Stationarity/complementarity of the box QP, max |a - clip(A^T lambda / 2, 0, 1)|.
KKT_TOL = 1e-9


def test_kkt_conditions_at_every_frame_of_the_paper_motion(case1):
    """min sum a^2, A a = b, 0 <= a <= 1: a = clip(A^T lambda / 2, 0, 1) for some lambda.

    Checked from the multipliers with the Lagrangian written out here: the bound multipliers
    mu_lo = max(0, -g), mu_hi = max(0, g) of g = A^T lambda - 2a must vanish off their bound.
    """
    _, so = case1
    A, b = so.problems.A_eq, so.problems.b_eq
    a, lam = so.solution.a, so.solution.multipliers
    g = np.einsum("nkm,nk->nm", A, lam) - 2.0 * a
    scale = np.abs(np.einsum("nkm,nk->nm", A, lam)).max(axis=1, keepdims=True) + 1.0
    at_lower, at_upper = a <= 1e-12, a >= 1.0 - 1e-12
    free = ~(at_lower | at_upper)
    assert np.all(np.abs(g[free]) <= KKT_TOL * np.broadcast_to(scale, g.shape)[free])
    assert np.all(g[at_lower] <= KKT_TOL * np.broadcast_to(scale, g.shape)[at_lower])  # mu_lo >= 0
    assert np.all(g[at_upper] >= -KKT_TOL * np.broadcast_to(scale, g.shape)[at_upper])  # mu_hi >= 0
    assert np.all((a >= 0) & (a <= 1))
    np.testing.assert_allclose(np.einsum("nkm,nm->nk", A, a), b, atol=1e-8)


def test_chunked_solve_equals_one_solve_of_all_frames(case1, monkeypatch):
    """A long motion goes to the QP in chunks (here 1001 frames in chunks of 300); frames
    are independent, so the numbers are those of one solve of every frame, and the result's
    forces and pulls are the ones stored."""
    from spinestab.optimize import static
    from spinestab.optimize.qp import solve_box_qp

    model, whole_so = case1
    monkeypatch.setattr(static, "QP_FRAMES_PER_CHUNK", 300)
    so = static.static_optimization(model, whole_so.motion)
    assert so.motion.n_frames > 3 * static.QP_FRAMES_PER_CHUNK
    whole = solve_box_qp(so.problems.A_eq, so.problems.b_eq, lower=0.0, upper=1.0, tol=1e-9)
    for name in ("a", "multipliers", "status", "residual", "iterations", "saturated_upper"):
        np.testing.assert_array_equal(getattr(so.solution, name), getattr(whole, name), name)
    np.testing.assert_array_equal(so.problems.A_eq_frames(10, 20), so.problems.A_eq[10:20])
    np.testing.assert_array_equal(so.force, so.active_force + so.passive_force)


def test_frame_slices_keep_the_muscle_points_whole():
    # 48 frames of a 48-muscle model: the points (m, 3) must not be cut as if per frame.
    from spinestab.mechanics.problem import evaluate_motion, frames_slice

    model = ss.load_model()
    task = ss.point_to_point([0, 0, 0], ss.from_clinical_deg([20, 0, 0]), duration=1.0, rate_hz=47)
    frames = evaluate_motion(model, task, second_derivatives=False)
    assert task.n_frames == model.n_muscles
    part = frames_slice(frames, 5, 9)
    np.testing.assert_array_equal(part.geometry.origin_S, model.muscles.origin_S)
    np.testing.assert_array_equal(part.geometry.direction_T, frames.geometry.direction_T[5:9])
    np.testing.assert_array_equal(part.moment_arm_T, frames.moment_arm_T[5:9])
