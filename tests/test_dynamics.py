"""Rigid-trunk dynamics about L5-S1, checked against hand-derived pendulum formulas, an
independent Euler-equation integrator and energy conservation.

Hand derivation used below (conventions.py: X anterior, Y superior, Z right; +q0 about Z
is extension). In pure flexion theta = -q0, R = Rz(q0), and the COM c = (0, d, 0) sees
gravity g_T = R^T (0, -g, 0) = (-g sin q0, -g cos q0, 0), so the gravity moment is
c x m g_T = (0, 0, m g d sin q0) = (0, 0, -m g d sin theta): a flexor (-Z) moment growing
with flexion. W = (0, 0, q0'), W x J W = 0 for a diagonal J, and Euler's equation gives the
muscle moment tau_z = J_zz q0'' - m g d sin q0 = -(J_zz alpha - m g d sin theta) with
alpha = theta''. The clinical flexor moment -tau_z is NOTES §4's N = J alpha - m g d sin theta.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation

from spinestab.conventions import GRAVITY, GRAVITY_DIRECTION_S, moment_to_clinical, to_clinical
from spinestab.mechanics import dynamics
from spinestab.mechanics.model import TrunkBody
from spinestab.mechanics.motion import point_to_point

pytestmark = pytest.mark.usefixtures("strict_fp")

M = 350.0 / GRAVITY
D = 0.35
MGD = 350.0 * D  # 122.5 N m (NOTES §3)

# Closed-form moments [N m]: round-off on O(100) N m values.
ATOL_MOMENT = 1e-10
# ODE integration with rtol 1e-10 / atol 1e-12 over <= 1 s of an unstable pendulum
# (divergence rate sqrt(m g d / J) = 4.8 1/s multiplies local errors by ~e^4.8 ~ 120)
# and a spline of the moment sampled at 1 kHz (error ~h^4 |tau''''| / 384 ~ 1e-11 N m).
ODE_RTOL, ODE_ATOL = 1e-10, 1e-12
ATOL_ROUNDTRIP_Q = 1e-7  # rad
ATOL_ROUNDTRIP_QD = 1e-6  # rad/s
# Energy of a conservative integration with rtol 1e-11 over 0.6 s; energies are O(100) J.
ATOL_ENERGY = 1e-6  # J
# Body angular velocity from central differences of scipy rotations, h = 1e-6 s:
# truncation ~h^2 |W|^3 ~ 1e-11, round-off ~eps/h ~ 2e-10 rad/s; times J |W| ~ 10 -> J.
H_FD = 1e-6
ATOL_ENERGY_FD = 1e-8  # J
# Two independent integrators of the same rigid body (rtol 1e-11) compared on R (O(1)).
ATOL_ROTATION = 1e-7
# Published planar-task values (NOTES §4) are rounded to 0.1 N m, or to 1 N m for the
# peak extensor moment; the peak times are quoted to about 0.01 s (31.3 N m "at 0.20 s"
# occurs at 0.1947 s).
PUBLISHED_TOL_SMALL, PUBLISHED_TOL_LARGE, PUBLISHED_TOL_TIME = 0.05, 0.5, 0.01


def scipy_R(q):
    return Rotation.from_euler("ZXY", np.atleast_2d(q)).as_matrix()


def skew(w):
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def body_velocity_reference(q, qd):
    """W from R = Rz(q0) Rx(q1) Ry(q2): W = q0' (Rx Ry)^T e_z + q1' Ry^T e_x + q2' e_y,
    each elementary rotation built by scipy."""
    Rx = Rotation.from_euler("X", q[1]).as_matrix()
    Ry = Rotation.from_euler("Y", q[2]).as_matrix()
    e = np.eye(3)
    return qd[0] * (Rx @ Ry).T @ e[2] + qd[1] * Ry.T @ e[0] + qd[2] * e[1]


def gravity_moment_reference(body, q):
    """Moment of m g about J, taken in S (r_S x F_S) and rotated into T."""
    R = scipy_R(q)
    com_S = np.einsum("nab,b->na", R, body.com_T)
    m_S = np.cross(com_S, body.mass * GRAVITY * np.array([0.0, -1.0, 0.0]))
    return np.einsum("nba,nb->na", R, m_S)


ANISO_INERTIA = np.array([[5.5, 0.4, -0.3], [0.4, 0.8, 0.2], [-0.3, 0.2, 5.0]])


# ------------------------------------------------------------------ planar flexion


@pytest.fixture
def flexion_60():
    return point_to_point(np.zeros(3), np.deg2rad([-60.0, 0.0, 0.0]), duration=1.0, rate_hz=1000.0)


def test_planar_flexion_moment_matches_pendulum_formula(flexion_60):
    body = TrunkBody()
    m = flexion_60
    tau = dynamics.required_muscle_moment(body, m.q, m.qd, m.qdd)
    theta, alpha = to_clinical(m.q)[:, 0], to_clinical(m.qdd)[:, 0]  # flexion angle, accel.
    flexor = body.inertia_T[2, 2] * alpha - MGD * np.sin(theta)
    np.testing.assert_allclose(moment_to_clinical(tau)[:, 2], flexor, rtol=0, atol=ATOL_MOMENT)
    np.testing.assert_allclose(tau[:, :2], 0.0, rtol=0, atol=ATOL_MOMENT)


# NOTES §4 table rows (J_zz, peak flexor, its time, peak extensor, its time). The row printed
# for J = 5.32 (27.0 N m, 136 N m) is what J = 5.30 gives (5.32 gives 27.16 N m), so the
# default J_zz = 5.3 is checked against it.
PUBLISHED_PLANAR = [
    (4.37, 21.4, 0.18, 130.0, 0.80),
    (5.30, 27.0, 0.19, 136.0, 0.79),
    (6.0, 31.3, 0.20, 141.0, 0.79),
]


@pytest.mark.parametrize("J_zz, flex, t_flex, ext, t_ext", PUBLISHED_PLANAR)
def test_planar_flexion_reproduces_published_moment_profile(J_zz, flex, t_flex, ext, t_ext):
    """60 deg of flexion in 1 s: peak flexor and extensor moments and the 106.1 N m extensor
    moment at 1 s from NOTES §4."""
    body = TrunkBody(inertia_T=np.diag([5.5, 0.3, J_zz]))
    m = point_to_point(np.zeros(3), np.deg2rad([-60.0, 0.0, 0.0]), duration=1.0, rate_hz=10000.0)
    tau_z = dynamics.required_muscle_moment(body, m.q, m.qd, m.qdd)[:, 2]  # + = extensor
    i_flex, i_ext = np.argmin(tau_z), np.argmax(tau_z)
    assert -tau_z[i_flex] == pytest.approx(flex, abs=PUBLISHED_TOL_SMALL)
    assert m.time[i_flex] == pytest.approx(t_flex, abs=PUBLISHED_TOL_TIME)
    assert tau_z[i_ext] == pytest.approx(ext, abs=PUBLISHED_TOL_LARGE)
    assert m.time[i_ext] == pytest.approx(t_ext, abs=PUBLISHED_TOL_TIME)
    assert tau_z[-1] == pytest.approx(106.1, abs=PUBLISHED_TOL_SMALL)


# ------------------------------------------------------------------ statics and gravity


def test_upright_static_needs_no_moment():
    z = np.zeros((1, 3))
    np.testing.assert_allclose(
        dynamics.required_muscle_moment(TrunkBody(), z, z, z), 0.0, atol=ATOL_MOMENT
    )
    np.testing.assert_allclose(dynamics.gravity_moment(TrunkBody(), z), 0.0, atol=ATOL_MOMENT)


@pytest.mark.parametrize("theta_deg", [10.0, 45.0, 90.0])
def test_gravity_moment_in_flexion(theta_deg):
    th = np.deg2rad(theta_deg)
    tau = dynamics.gravity_moment(TrunkBody(), [[-th, 0.0, 0.0]])[0]
    np.testing.assert_allclose(tau, [0.0, 0.0, -MGD * np.sin(th)], atol=ATOL_MOMENT)


@pytest.mark.parametrize("phi_deg", [-30.0, 20.0])
def test_gravity_moment_in_lateral_bending(phi_deg):
    """Right bending phi = q1 about X: COM at (0, d cos phi, d sin phi) in S, and
    r x m g = (m g d sin phi, 0, 0); X is unchanged by Rx, so the same holds in T. Gravity
    pushes further into the bend (+X is right bending)."""
    ph = np.deg2rad(phi_deg)
    tau = dynamics.gravity_moment(TrunkBody(), [[0.0, ph, 0.0]])[0]
    np.testing.assert_allclose(tau, [MGD * np.sin(ph), 0.0, 0.0], atol=ATOL_MOMENT)


def test_axial_rotation_alone_has_no_gravity_moment():
    tau = dynamics.gravity_moment(TrunkBody(), [[0.0, 0.0, 0.7]])
    np.testing.assert_allclose(tau, 0.0, atol=ATOL_MOMENT)


def test_gravity_moment_at_3d_postures_with_offset_com(rng):
    body = TrunkBody(com_T=np.array([0.03, 0.33, -0.02]))
    q = np.deg2rad(rng.uniform(-60, 60, size=(10, 3)))
    np.testing.assert_allclose(
        dynamics.gravity_moment(body, q),
        gravity_moment_reference(body, q),
        rtol=0,
        atol=ATOL_MOMENT,
    )


def test_required_moment_static_3d_posture_balances_gravity(rng):
    q = np.deg2rad(rng.uniform(-60, 60, size=(5, 3)))
    z = np.zeros_like(q)
    np.testing.assert_allclose(
        dynamics.required_muscle_moment(TrunkBody(), q, z, z),
        -gravity_moment_reference(TrunkBody(), q),
        atol=ATOL_MOMENT,
    )


def test_body_velocity_matches_reference(rng):
    q = np.deg2rad(rng.uniform(-60, 60, size=(6, 3)))
    qd = rng.normal(size=(6, 3))
    W = dynamics.body_velocity(q, qd)
    for i in range(6):
        np.testing.assert_allclose(W[i], body_velocity_reference(q[i], qd[i]), atol=1e-14)


# ------------------------------------------------------------------ inverse -> forward


@pytest.mark.parametrize(
    "inertia", [np.diag([5.5, 0.3, 5.3]), ANISO_INERTIA], ids=["default", "anisotropic"]
)
def test_inverse_then_forward_dynamics_reproduces_3d_motion(inertia):
    body = TrunkBody(inertia_T=inertia)
    m = point_to_point(np.zeros(3), np.deg2rad([-40.0, 15.0, 20.0]), duration=1.0, rate_hz=1000.0)
    tau = dynamics.required_muscle_moment(body, m.q, m.qd, m.qdd)
    tau_of_t = CubicSpline(m.time, tau, axis=0)

    def rhs(t, y):
        qdd = dynamics.generalised_acceleration(body, y[None, :3], y[None, 3:], tau_of_t(t)[None])[
            0
        ]
        return np.concatenate([y[3:], qdd])

    sol = solve_ivp(
        rhs,
        (m.time[0], m.time[-1]),
        np.concatenate([m.q[0], m.qd[0]]),
        method="DOP853",
        t_eval=m.time,
        rtol=ODE_RTOL,
        atol=ODE_ATOL,
    )
    assert sol.success
    np.testing.assert_allclose(sol.y[:3].T, m.q, rtol=0, atol=ATOL_ROUNDTRIP_Q)
    np.testing.assert_allclose(sol.y[3:].T, m.qd, rtol=0, atol=ATOL_ROUNDTRIP_QD)
    # The motion really is 3-D and the gyroscopic/coupling terms are exercised.
    assert np.all(np.ptp(m.q, axis=0) > np.deg2rad(14.0))


def test_forward_dynamics_is_the_inverse_of_inverse_dynamics_pointwise(rng):
    body = TrunkBody(inertia_T=ANISO_INERTIA, com_T=np.array([0.02, 0.35, 0.01]))
    q = np.deg2rad(rng.uniform(-60, 60, size=(8, 3)))
    qd, qdd = rng.normal(size=(8, 3)), rng.normal(size=(8, 3))
    tau = dynamics.required_muscle_moment(body, q, qd, qdd)
    np.testing.assert_allclose(
        dynamics.generalised_acceleration(body, q, qd, tau), qdd, rtol=0, atol=1e-10
    )


# ------------------------------------------------------------------ energy


def own_energy(body, q, qd):
    """KE from W = vee(R^T dR/dt) (central differences of scipy's R along qdot), PE from the
    COM height y_S = (R c)_y."""
    out = []
    for qi, qdi in zip(q, qd):
        R = scipy_R(qi)[0]
        Rdot = (scipy_R(qi + H_FD * qdi)[0] - scipy_R(qi - H_FD * qdi)[0]) / (2 * H_FD)
        S = R.T @ Rdot
        W = np.array([S[2, 1], S[0, 2], S[1, 0]])
        out.append(0.5 * W @ body.inertia_T @ W + body.mass * GRAVITY * (R @ body.com_T)[1])
    return np.array(out)


@pytest.mark.parametrize(
    "inertia", [np.diag([5.5, 0.3, 5.3]), ANISO_INERTIA], ids=["default", "anisotropic"]
)
def test_free_pendulum_conserves_energy(inertia):
    body = TrunkBody(inertia_T=inertia)

    def rhs(t, y):
        qdd = dynamics.generalised_acceleration(body, y[None, :3], y[None, 3:], np.zeros((1, 3)))[0]
        return np.concatenate([y[3:], qdd])

    y0 = np.array([-0.2, 0.1, 0.3, 0.5, -0.3, 1.0])
    t = np.linspace(0.0, 0.6, 61)
    sol = solve_ivp(rhs, (0.0, 0.6), y0, method="DOP853", t_eval=t, rtol=1e-11, atol=1e-13)
    assert sol.success
    q, qd = sol.y[:3].T, sol.y[3:].T
    assert np.max(np.abs(q[:, 1])) < np.deg2rad(80.0)  # far from gimbal lock
    mine = own_energy(body, q, qd)
    np.testing.assert_allclose(
        dynamics.mechanical_energy(body, q, qd), mine, rtol=0, atol=ATOL_ENERGY_FD
    )
    np.testing.assert_allclose(mine, np.full_like(mine, mine[0]), rtol=0, atol=ATOL_ENERGY)
    # Not trivially constant: gravity turns tens of joules into kinetic energy.
    kinetic = 0.5 * np.einsum(
        "na,ab,nb->n", dynamics.body_velocity(q, qd), inertia, dynamics.body_velocity(q, qd)
    )
    assert np.ptp(kinetic) > 10.0


# ------------------------------------------------------------------ gyroscopic terms


def euler_reference(body, R0, W0, t_eval, external_moment_T):
    """Integrate R' = R [W]x, J W' = tau - W x J W with gravity m c x (R^T g_S) added."""
    J, Jinv = body.inertia_T, np.linalg.inv(body.inertia_T)
    g_S = GRAVITY * np.array([0.0, -1.0, 0.0])

    def rhs(t, y):
        R, W = y[:9].reshape(3, 3), y[9:]
        tau = external_moment_T + body.mass * np.cross(body.com_T, R.T @ g_S)
        return np.concatenate([(R @ skew(W)).ravel(), Jinv @ (tau - np.cross(W, J @ W))])

    sol = solve_ivp(
        rhs,
        (t_eval[0], t_eval[-1]),
        np.concatenate([R0.ravel(), W0]),
        method="DOP853",
        t_eval=t_eval,
        rtol=1e-11,
        atol=1e-13,
    )
    assert sol.success
    return sol.y[:9].T.reshape(-1, 3, 3), sol.y[9:].T


def cardan_forward(body, q0, qd0, t_eval, external_moment_T):
    def rhs(t, y):
        qdd = dynamics.generalised_acceleration(
            body, y[None, :3], y[None, 3:], external_moment_T[None]
        )[0]
        return np.concatenate([y[3:], qdd])

    sol = solve_ivp(
        rhs,
        (t_eval[0], t_eval[-1]),
        np.concatenate([q0, qd0]),
        method="DOP853",
        t_eval=t_eval,
        rtol=1e-11,
        atol=1e-13,
    )
    assert sol.success
    return sol.y[:3].T, sol.y[3:].T


@pytest.mark.parametrize("case", ["torque_free", "gravity_and_load"])
def test_cardan_forward_dynamics_matches_euler_equations(case):
    if case == "torque_free":
        body = TrunkBody(com_T=np.zeros(3), inertia_T=ANISO_INERTIA)
        tau_ext = np.zeros(3)
    else:
        body = TrunkBody(com_T=np.array([0.02, 0.35, -0.01]), inertia_T=ANISO_INERTIA)
        tau_ext = np.array([30.0, -5.0, 60.0])
    q0 = np.array([0.1, -0.2, 0.3])
    qd0 = np.array([0.8, 1.2, 2.5])  # spins about all three Cardan axes
    W0 = body_velocity_reference(q0, qd0)
    t = np.linspace(0.0, 0.8, 41)
    q, qd = cardan_forward(body, q0, qd0, t, tau_ext)
    assert np.max(np.abs(q[:, 1])) < np.deg2rad(80.0)
    R_ref, W_ref = euler_reference(body, scipy_R(q0)[0], W0, t, tau_ext)
    np.testing.assert_allclose(scipy_R(q), R_ref, rtol=0, atol=ATOL_ROTATION)
    np.testing.assert_allclose(
        dynamics.body_velocity(q, qd), W_ref, rtol=0, atol=ATOL_ROTATION * 10
    )
    # The gyroscopic term matters here: without it W would change only through tau.
    assert np.max(np.abs(W_ref - W0)) > 0.1
    if case == "torque_free":
        # Spatial angular momentum R J W is conserved without torque.
        h = np.einsum("nab,bc,nc->na", scipy_R(q), body.inertia_T, dynamics.body_velocity(q, qd))
        np.testing.assert_allclose(h, np.broadcast_to(h[0], h.shape), rtol=0, atol=ATOL_ROTATION)


def test_cross_is_numpy_cross_bit_for_bit(rng):
    a, b, c = rng.normal(size=(50, 3)), rng.normal(size=(50, 3)), rng.normal(size=3)
    for x, y in ((a, b), (c, b), (a, c), (c, c)):
        assert np.array_equal(dynamics.cross(x, y), np.cross(x, y))


def test_body_kinematics_is_what_the_separate_functions_give(rng):
    # One evaluation of E, R and Edot shared by the inverse dynamics and the joint load:
    # the same values as each function computing its own, bit for bit.
    q, qd, qdd = (rng.normal(scale=0.5, size=(40, 3)) for _ in range(3))
    kin = dynamics.body_kinematics(q, qd, qdd)
    assert np.array_equal(kin.angular_velocity_T, dynamics.body_velocity(q, qd))
    assert np.array_equal(kin.angular_acceleration_T, dynamics.body_acceleration(q, qd, qdd))
    body = TrunkBody(
        mass=38.0, com_T=np.array([0.02, 0.25, -0.01]), inertia_T=np.diag([1.5, 0.6, 1.4])
    )
    g_moment = dynamics.gravity_moment(body, q)
    assert np.array_equal(dynamics.gravity_moment(body, q, gravity_T=kin.gravity_T), g_moment)
    # gravity_T is R_ST^T g_S, R_ST = Rz(q0) Rx(q1) Ry(q2) (intrinsic Z-X-Y)
    R = Rotation.from_euler("ZXY", q).as_matrix()
    g_S = GRAVITY * GRAVITY_DIRECTION_S
    np.testing.assert_allclose(kin.gravity_T, np.einsum("nba,b->na", R, g_S), atol=1e-13)
    ext = rng.normal(size=(40, 3))
    assert np.array_equal(
        dynamics.required_muscle_moment(body, q, qd, qdd, ext, motion=kin),
        dynamics.required_muscle_moment(body, q, qd, qdd, ext),
    )
    pull = rng.normal(scale=100.0, size=(40, 3))
    shared = dynamics.joint_load(body, q, qd, qdd, pull, motion=kin)
    own = dynamics.joint_load(body, q, qd, qdd, pull)
    for name in ("compression", "shear_anterior", "shear_right"):
        assert np.array_equal(getattr(shared, name), getattr(own, name))
