"""The multi-level lumbar chain: source loading, kinematics, inverse dynamics, optimisation."""

from __future__ import annotations

import dataclasses
import gc
import shutil
import weakref

import numpy as np
import pytest

from spinestab.errors import InputError
from spinestab.io import christophy
from spinestab.io.bundled import bundled_path
from spinestab.io.muscle_table import load_model
from spinestab.mechanics import chain_dynamics as cd
from spinestab.mechanics.chain import (
    LEVELS,
    chain_from_single_joint,
    mode_matrix,
    per_model,
    straight_line_chain,
)
from spinestab.mechanics.chain_kinematics import chain_geometry
from spinestab.mechanics.chain_problem import chain_problems
from spinestab.mechanics.motion import point_to_point
from spinestab.optimize.chain_static import chain_static_optimization
from spinestab.optimize.qp import solve_box_qp
from spinestab.optimize.static import static_optimization
from spinestab.status import Status


@pytest.fixture(scope="module")
def source():
    return christophy.load_christophy_chain()


@pytest.fixture(scope="module")
def chain(source):
    return source.model


def rhythm_posture(model, deg):
    return mode_matrix(model, "rhythm") @ np.radians(deg)


# --- the model ------------------------------------------------------------------------


def test_per_model_values_are_built_once_and_leave_with_their_model(chain):
    class Value:
        pass

    built = []

    @per_model
    def derived(model):
        built.append(model)
        return Value()

    other = dataclasses.replace(chain)  # an equal model, another object
    first = derived(other)
    assert derived(other) is first and len(built) == 1
    assert derived(chain) is not first and len(built) == 2
    alive = weakref.ref(first)
    del first, other
    built.clear()
    gc.collect()
    assert alive() is None  # the cache does not keep a value past its model


def test_source_chain(source, chain):
    # 238 fascicles; the 20 whose points all lie on the torso and humeri cross no level.
    assert chain.n_muscles + len(source.dropped) == 238
    assert set(source.dropped) == {
        f"{p}_{s}"
        for s in "rl"
        for p in ("LTpT_T1", "LD_L1", "LD_T12", "LD_T11", "LD_T10", "LD_T9", "LD_T8", "LD_T7")
        + ("LD_R12", "LD_R11")
    }
    # Joint centres: the source's location_in_parent chain, relative to L5-S1 (hand sums).
    np.testing.assert_allclose(chain.joint_centre_S[1], [0.010, 0.0296, 0.0], atol=1e-12)
    np.testing.assert_allclose(chain.joint_centre_S[2], [0.009, 0.0641, 0.0], atol=1e-12)
    np.testing.assert_allclose(chain.joint_centre_S[4], [-0.0071, 0.1254, 0.0], atol=1e-12)
    # Masses: vertebrae as in the source; L1 + torso together.
    np.testing.assert_allclose(chain.mass, [1.824, 1.799, 1.670, 1.689, 1.677 + 18.619])
    # The rhythm: L5-S1 takes 12.5 % of the flexion, L1-L2 25.5 %; shares sum to one.
    assert chain.rhythm[0, 0] == 0.125 and chain.rhythm[4, 0] == 0.255
    np.testing.assert_allclose(chain.rhythm.sum(axis=0), 1.0, atol=2e-4)
    # Passive stiffness: 10 N·m over half of L5-S1's 17.8 deg flexion-extension range.
    assert chain.passive_stiffness[0, 0] == pytest.approx(10.0 / np.radians(8.9))
    # The erratum: LTpT_T12_l is the mirror of LTpT_T12_r.
    i, j = chain.names.index("LTpT_T12_r"), chain.names.index("LTpT_T12_l")
    a, b = chain.path_start[i], chain.path_start[j]
    np.testing.assert_allclose(chain.point_S[b] * [1, 1, -1], chain.point_S[a], atol=1e-12)


def test_model_is_immutable(chain):
    with pytest.raises(ValueError):
        chain.point_S[0, 0] = 1.0


# --- kinematics -----------------------------------------------------------------------


def test_moment_arms_match_finite_differences(chain):
    q = np.random.default_rng(3).normal(0.0, 0.15, 15)
    g = chain_geometry(chain, q)
    h = 1e-6
    fd = np.empty((chain.n_muscles, 15))
    for k in range(15):
        e = np.zeros(15)
        e[k] = h
        fd[:, k] = (
            chain_geometry(chain, q + e).length[0] - chain_geometry(chain, q - e).length[0]
        ) / (2 * h)
    np.testing.assert_allclose(g.moment_arm[0], fd, atol=1e-9)
    # Levels a fascicle does not span get zero moment arm.
    crossed = np.repeat(chain.crossed_levels(), 3, axis=1)
    assert np.all(g.moment_arm[0][~crossed] == 0.0)


def test_level_moments_are_the_generalised_forces(chain):
    # Virtual work: E_j^T (moment per unit tension about level j) = -dL/dq_j.
    q = np.random.default_rng(4).normal(0.0, 0.2, (3, 15))
    g = chain_geometry(chain, q)
    gen = np.einsum("njab,nmja->nmjb", g.pose.E, g.level_moment_arm).reshape(3, -1, 15)
    np.testing.assert_allclose(gen, -g.moment_arm, atol=1e-14)


def test_straight_lines_against_the_source_paths(chain):
    reduced, keep = straight_line_chain(chain)
    q = rhythm_posture(chain, [-30.0, 0.0, 0.0])
    full = chain_geometry(chain, q).moment_arm[0][keep]
    line = chain_geometry(reduced, q).moment_arm[0]
    err = np.abs(full - line).max(axis=1)
    two_point = np.diff(chain.path_start)[keep] == 2
    assert np.all(err[two_point] == 0.0)
    # The via points matter: centimetres of moment arm on the long erector fascicles.
    assert err[~two_point].max() > 0.01


# --- inverse dynamics -----------------------------------------------------------------


def test_inverse_dynamics_satisfies_lagranges_equations(chain):
    """E^T (inertial - gravity) = d/dt dT/dqdot - dT/dq + dU/dq, by finite differences."""
    rng = np.random.default_rng(5)
    q, qd, qdd = rng.normal(0, 0.1, 15), rng.normal(0, 0.5, 15), rng.normal(0, 2.0, 15)
    dyn = cd.level_dynamics(chain, q, qd, qdd)
    Q = cd.generalised_moment(dyn.pose, dyn.inertial - dyn.gravity)[0]

    def momentum(qq, vv):  # T is quadratic in qdot: central differences are exact
        out = np.empty(15)
        for k in range(15):
            e = np.zeros(15)
            e[k] = 1e-3
            out[k] = (cd.kinetic_energy(chain, qq, vv + e) - cd.kinetic_energy(chain, qq, vv - e))[
                0
            ] / 2e-3
        return out

    ht = 1e-4
    dp = (
        momentum(q + qd * ht + 0.5 * qdd * ht**2, qd + qdd * ht)
        - momentum(q - qd * ht + 0.5 * qdd * ht**2, qd - qdd * ht)
    ) / (2 * ht)
    dT, dU = np.empty(15), np.empty(15)
    for k in range(15):
        e = np.zeros(15)
        e[k] = 1e-6
        dT[k] = (cd.kinetic_energy(chain, q + e, qd) - cd.kinetic_energy(chain, q - e, qd))[
            0
        ] / 2e-6
        dU[k] = (cd.gravity_potential(chain, q + e) - cd.gravity_potential(chain, q - e))[0] / 2e-6
    np.testing.assert_allclose(Q, dp - dT + dU, atol=2e-6 * np.abs(Q).max())


def test_top_level_by_hand(chain):
    # Upright and still, L1-L2 holds the weight of L1 + torso: lever x (centre of mass
    # minus joint centre) along X gives -x m g about Z on the upper body, so the muscles
    # must supply +x m g. X positions from the source's offsets, relative to L5-S1:
    centre = -0.0071  # L1-L2 centre: sum of the location_in_parent X chain
    l1 = centre - 0.0014  # L1 origin = centre - the joint's location in L1
    torso = l1 + 0.0025  # torsojnt location_in_parent
    com = (1.677 * (l1 + 0.039) + 18.619 * (torso + 0.0046)) / (1.677 + 18.619)
    expected = (com - centre) * (1.677 + 18.619) * 9.81
    dyn = cd.level_dynamics(chain, np.zeros(15))
    assert dyn.required_muscle[0, 4, 2] == pytest.approx(expected, rel=1e-12)
    assert dyn.required_muscle[0, 4, 2] == pytest.approx(1.6597, abs=1e-4)
    np.testing.assert_allclose(dyn.required_muscle[0, :, :2], 0.0, atol=1e-12)


def test_passive_moment_is_minus_stiffness_times_angle(chain):
    q = np.zeros(15)
    q[6] = np.radians(-2.0)  # L3-L4 flexion
    dyn = cd.level_dynamics(chain, q)
    gen = cd.generalised_moment(dyn.pose, dyn.passive)[0]
    np.testing.assert_allclose(gen, -chain.passive_stiffness.reshape(-1) * q, atol=1e-12)
    assert dyn.passive[0, 2, 2] == pytest.approx(chain.passive_stiffness[2, 0] * np.radians(2))


# --- the single-joint limit -----------------------------------------------------------


def test_single_joint_limit_reproduces_the_single_joint_model(chain):
    model = load_model()
    limit = chain_from_single_joint(model, chain)
    motion = point_to_point(np.zeros(3), np.radians([-60.0, 0.0, 0.0]), duration=1.0, rate_hz=100.0)
    single = static_optimization(model, motion)

    def pad(x):
        out = np.zeros((x.shape[0], 15))
        out[:, :3] = x
        return out

    res = chain_static_optimization(
        limit, pad(motion.q), pad(motion.qd), pad(motion.qdd), mode="l5s1"
    )
    np.testing.assert_allclose(
        res.problems.dynamics.required_muscle[:, 0], single.frames.required_moment_T, atol=1e-10
    )
    np.testing.assert_array_equal(res.status, single.status)
    np.testing.assert_allclose(res.activation, single.activation, atol=1e-9)
    np.testing.assert_allclose(
        res.loads.compression[:, 0], single.joint_load.compression, rtol=1e-10
    )
    np.testing.assert_allclose(
        res.loads.shear_anterior[:, 0], single.joint_load.shear_anterior, rtol=1e-9, atol=1e-9
    )


# --- static optimisation --------------------------------------------------------------


def test_independent_levels_balance_every_level(chain):
    q = np.array([rhythm_posture(chain, [-d, 0.0, 0.0]) for d in (0.0, 20.0, 40.0)])
    res = chain_static_optimization(chain, q)
    assert res.feasible
    np.testing.assert_allclose(res.level_residual, 0.0, atol=1e-6)
    assert np.all(res.activation >= 0.0) and np.all(res.activation <= 1.0)
    # Compression grows down the spine and with flexion.
    assert np.all(res.loads.compression[2] > res.loads.compression[0])
    assert res.loads.compression[2, 0] > res.loads.compression[2, 4]


def test_rhythm_balances_the_virtual_work_only(chain):
    q = rhythm_posture(chain, [-30.0, 0.0, 0.0])[None]
    res = chain_static_optimization(chain, q, mode="rhythm")
    assert res.feasible
    C = mode_matrix(chain, "rhythm")
    gen = cd.generalised_moment(res.problems.dynamics.pose, res.level_residual)
    np.testing.assert_allclose(gen @ C, 0.0, atol=1e-6)
    # ... but not each level: the rhythm leaves moment to passive tissue level by level.
    assert np.abs(res.level_residual[0, :, 2]).max() > 1.0
    # Fewer constraints, less activation than with independent levels.
    ind = chain_static_optimization(chain, q)
    assert np.sum(res.activation**2) < np.sum(ind.activation**2)


def test_chain_qp_against_a_generic_solver(chain):
    cvxpy = pytest.importorskip("cvxpy")
    q = np.array([rhythm_posture(chain, [-d, 5.0, 0.0]) for d in (10.0, 35.0)])
    p = chain_problems(chain, q)
    sol = solve_box_qp(p.A_eq, p.b_eq, max_iter=200)
    for k in range(2):
        a = cvxpy.Variable(chain.n_muscles)
        prob = cvxpy.Problem(
            cvxpy.Minimize(cvxpy.sum_squares(a)), [p.A_eq[k] @ a == p.b_eq[k], a >= 0, a <= 1]
        )
        prob.solve(solver=cvxpy.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
        assert sol.status[k] == Status.OPTIMAL
        np.testing.assert_allclose(sol.a[k], a.value, atol=1e-5)
        assert np.sum(sol.a[k] ** 2) <= np.sum(a.value**2) + 1e-7


def test_infeasible_levels_report_deficit_and_saturation(chain):
    # 2 deg of independent axial rotation at L5-S1: 15 N·m of disc torque the fascicles
    # crossing that level cannot resist.
    q = np.zeros((1, 15))
    q[0, 2] = np.radians(2.0)
    res = chain_static_optimization(chain, q)
    assert res.status[0] == Status.INFEASIBLE
    assert "L5-S1" in res.infeasible_levels(0)
    assert np.abs(res.level_deficit[0, 0]).max() > 1.0
    assert len(res.saturated(0)) > 0


def test_qp_validates_equation_count():
    with pytest.raises(ValueError, match="n_equations"):
        solve_box_qp(np.zeros((2, 15, 4)), np.zeros((2, 3)))


# --- bad input ------------------------------------------------------------------------


@pytest.fixture()
def source_copy(tmp_path):
    base = bundled_path(christophy.DATA_DIR)
    for name in (christophy.OSIM_FILE, christophy.MUSCLE_FILE, christophy.STIFFNESS_FILE):
        shutil.copy(base / name, tmp_path / name)
    return tmp_path


def build(path):
    return christophy.build_chain(
        path / christophy.OSIM_FILE, path / christophy.MUSCLE_FILE, path / christophy.STIFFNESS_FILE
    )


def test_missing_joint_is_named(source_copy):
    f = source_copy / christophy.OSIM_FILE
    f.write_text(f.read_text().replace('"L3_L4_IVDjnt"', '"L3_L4_other"'))
    with pytest.raises(InputError, match="L3_L4_IVDjnt"):
        build(source_copy)


def test_unknown_segment_is_named(source_copy):
    f = source_copy / christophy.MUSCLE_FILE
    f.write_text(f.read_text().replace("segment lumbar1\n", "segment femur\n", 1))
    with pytest.raises(InputError, match="femur"):
        build(source_copy)


def test_level_without_stiffness_is_named(source_copy):
    f = source_copy / christophy.STIFFNESS_FILE
    f.write_text("\n".join(line for line in f.read_text().splitlines() if "L2-L3" not in line))
    with pytest.raises(InputError, match="L2-L3"):
        build(source_copy)


def test_levels_are_bottom_up():
    assert LEVELS[0] == "L5-S1" and LEVELS[-1] == "L1-L2"


def test_top_level_with_acceleration_by_hand(chain):
    # Upright, at rest, L1-L2 accelerating in extension at 2 rad/s^2: the top body turns
    # about the L1-L2 centre, so the moment needed about Z grows by (I_zz + m d^2) alpha
    # (parallel-axis theorem, d the in-plane distance from the centre to the mass centre).
    alpha = 2.0
    qdd = np.zeros(15)
    qdd[12] = alpha
    still = cd.level_dynamics(chain, np.zeros(15))
    moving = cd.level_dynamics(chain, np.zeros(15), np.zeros(15), qdd)
    d = chain.com_S[4] - chain.joint_centre_S[4]
    expected = (chain.inertia_S[4, 2, 2] + chain.mass[4] * (d[0] ** 2 + d[1] ** 2)) * alpha
    gained = moving.required_muscle[0, 4, 2] - still.required_muscle[0, 4, 2]
    assert gained == pytest.approx(expected, rel=1e-12)
    # One level down (L2-L3): I alpha plus the moment of m a_com about that centre, with
    # a_com = alpha e_z x d (the body starts from rest).
    a_com = np.cross([0.0, 0.0, alpha], d)
    lever = chain.com_S[4] - chain.joint_centre_S[3]
    below = chain.inertia_S[4, 2, 2] * alpha + chain.mass[4] * np.cross(lever, a_com)[2]
    gained = moving.required_muscle[0, 3, 2] - still.required_muscle[0, 3, 2]
    assert gained == pytest.approx(below, rel=1e-12)
    # A sagittal motion loads no level in lateral bending or axial rotation.
    np.testing.assert_allclose(moving.required_muscle[0, :, :2], 0.0, atol=1e-12)
