"""Orientation and muscle geometry, checked against scipy, finite differences and hand cases.

Independent references: ``scipy.spatial.transform.Rotation`` for R_ST(q); central
differences of scipy rotations and of lengths |R p_TI - p_SO| computed here; the
definition of body angular velocity [W]x = R^T dR/dt; the moment of a force, r x F.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from conftest import TINY_INSERTION_T, TINY_ORIGIN_S, random_muscles, random_postures
from spinestab.mechanics import kinematics

pytestmark = pytest.mark.usefixtures("strict_fp")

# Orthonormality / agreement of two closed forms: only round-off of a few products.
ATOL_EXACT = 1e-13
# First derivatives by central differences with h = 1e-6 rad: truncation ~h^2 = 1e-12,
# round-off ~eps/h ~ 2e-10 on O(1) entries.
H_FD1 = 1e-6
ATOL_FD1 = 1e-8
# Second derivatives by the 4-point mixed central difference with h = 1e-4 rad:
# truncation ~h^2 = 1e-8, round-off ~eps/h^2 ~ 2e-8.
H_FD2 = 1e-4
ATOL_FD2 = 1e-6
# Lengths are ~0.3 m, so length derivatives carry a factor ~0.3 on the errors above.
ATOL_LEN_FD1 = 3e-9  # m/rad
ATOL_LEN_FD2 = 3e-7  # m/rad^2

N_POSTURES = 12
N_RANDOM_MUSCLES = 10


def scipy_R(q) -> np.ndarray:
    """R_ST from scipy: intrinsic Z-X-Y Cardan angles (upper-case = intrinsic)."""
    return Rotation.from_euler("ZXY", np.atleast_2d(q)).as_matrix()


def skew(w) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def vee(S) -> np.ndarray:
    return np.array([S[2, 1], S[0, 2], S[1, 0]])


def lengths_reference(origin_S, insertion_T, q) -> np.ndarray:
    """|R_ST(q) p_TI - p_SO| with scipy's rotation, shape (n, m)."""
    R = scipy_R(q)
    d = np.einsum("nab,mb->nma", R, insertion_T) - origin_S[None]
    return np.linalg.norm(d, axis=-1)


@pytest.fixture
def postures(rng):
    return random_postures(rng, N_POSTURES)


# ---------------------------------------------------------------- rotation matrices


def test_rotation_is_identity_at_upright():
    np.testing.assert_array_equal(kinematics.rotation(np.zeros(3))[0], np.eye(3))


@settings(deadline=None, max_examples=50)
@given(st.lists(st.floats(-np.pi, np.pi), min_size=3, max_size=3))
def test_rotation_is_proper_orthonormal(q):
    R = kinematics.rotation(q)[0]
    np.testing.assert_allclose(R.T @ R, np.eye(3), rtol=0, atol=ATOL_EXACT)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=ATOL_EXACT)


def test_rotation_matches_scipy_intrinsic_zxy(postures):
    np.testing.assert_allclose(
        kinematics.rotation(postures), scipy_R(postures), rtol=0, atol=ATOL_EXACT
    )


def test_rotation_senses_match_conventions():
    """+q0 extension tips the trunk's long axis backwards, +q1 to the right, +q2 turns the
    front to the left (conventions.py), read off the columns of R_ST."""
    a = 0.3
    up = kinematics.rotation([a, 0, 0])[0][:, 1]  # trunk Y axis in S
    assert up[0] < 0 and up[1] > 0  # posterior tilt = extension
    up = kinematics.rotation([0, a, 0])[0][:, 1]
    assert up[2] > 0  # towards +Z = right
    front = kinematics.rotation([0, 0, a])[0][:, 0]  # trunk X axis in S
    assert front[2] < 0  # towards -Z = left


def test_rotation_derivatives_match_central_differences(postures):
    R, dR, d2R = kinematics.rotation_derivatives(postures)
    np.testing.assert_allclose(R, scipy_R(postures), rtol=0, atol=ATOL_EXACT)
    eye = np.eye(3)
    for k in range(3):
        fd = (scipy_R(postures + H_FD1 * eye[k]) - scipy_R(postures - H_FD1 * eye[k])) / (2 * H_FD1)
        np.testing.assert_allclose(dR[:, k], fd, rtol=0, atol=ATOL_FD1, err_msg=f"dR/dq{k}")
        for j in range(3):
            np.testing.assert_allclose(
                d2R[:, k, j],
                second_difference(postures, k, j),
                rtol=0,
                atol=ATOL_FD2,
                err_msg=f"d2R/dq{k}dq{j}",
            )


def second_difference(postures, k, j):
    """Central second difference of the reference rotation in q_k and q_j, (n, 3, 3)."""
    hk, hj = H_FD2 * np.eye(3)[k], H_FD2 * np.eye(3)[j]
    return (
        scipy_R(postures + hk + hj)
        - scipy_R(postures + hk - hj)
        - scipy_R(postures - hk + hj)
        + scipy_R(postures - hk - hj)
    ) / (4 * H_FD2**2)


def test_rotation_hessian_form_is_the_contracted_second_derivatives(rng, postures):
    """u . (d2R/dq_k dq_j) v without the stack: equal to the stack contracted (rounding) and
    to central differences of u . R v; per-frame vectors too; symmetric."""
    u, v = rng.normal(size=3), rng.normal(size=3)
    _, _, d2R = kinematics.rotation_derivatives(postures)
    form = kinematics.rotation_hessian_form(postures, u, v)
    np.testing.assert_allclose(
        form, np.einsum("a,nkjab,b->nkj", u, d2R, v), rtol=0, atol=ATOL_EXACT
    )
    np.testing.assert_array_equal(form, np.swapaxes(form, 1, 2))
    atol = ATOL_FD2 * 9 * np.abs(u).max() * np.abs(v).max()  # nine entries of d2R
    for k in range(3):
        for j in range(3):
            fd2 = second_difference(postures, k, j)
            np.testing.assert_allclose(form[:, k, j], fd2 @ v @ u, rtol=0, atol=atol)
    U, V = rng.normal(size=(postures.shape[0], 3)), rng.normal(size=(postures.shape[0], 3))
    np.testing.assert_allclose(
        kinematics.rotation_hessian_form(postures, U, V),
        np.einsum("na,nkjab,nb->nkj", U, d2R, V),
        rtol=0,
        atol=ATOL_EXACT,
    )


# ---------------------------------------------------------------- angular velocity map


def test_angular_velocity_map_matches_rotation_rate(rng, postures):
    """W = E qdot must equal vee(R^T dR/dt), dR/dt by central differences of scipy's R."""
    qd = rng.normal(size=postures.shape)
    E = kinematics.angular_velocity_map(postures)
    Rdot = (scipy_R(postures + H_FD1 * qd) - scipy_R(postures - H_FD1 * qd)) / (2 * H_FD1)
    R = scipy_R(postures)
    for i in range(len(postures)):
        S = R[i].T @ Rdot[i]
        np.testing.assert_allclose(S + S.T, 0.0, atol=ATOL_FD1)  # skew within FD error
        np.testing.assert_allclose(E[i] @ qd[i], vee(S), rtol=0, atol=ATOL_FD1)


def test_angular_velocity_map_determinant_is_cos_q1(postures):
    """Hand-derived: det E = cos(q1), so E is singular only at +-90 deg of lateral bending."""
    np.testing.assert_allclose(
        np.linalg.det(kinematics.angular_velocity_map(postures)),
        np.cos(postures[:, 1]),
        rtol=0,
        atol=ATOL_EXACT,
    )


def test_angular_velocity_map_at_upright_is_a_permutation():
    """At q = 0, qdot0 spins about Z, qdot1 about X, qdot2 about Y."""
    E = kinematics.angular_velocity_map(np.zeros(3))[0]
    np.testing.assert_array_equal(E, [[0, 1, 0], [0, 0, 1], [1, 0, 0]])


def test_angular_velocity_map_rate_matches_central_differences(rng, postures):
    qd = rng.normal(size=postures.shape)
    Ed = kinematics.angular_velocity_map_rate(postures, qd)
    fd = (
        kinematics.angular_velocity_map(postures + H_FD1 * qd)
        - kinematics.angular_velocity_map(postures - H_FD1 * qd)
    ) / (2 * H_FD1)
    np.testing.assert_allclose(Ed, fd, rtol=0, atol=ATOL_FD1)


def test_body_rates_are_the_maps_multiplied_out(rng, postures):
    """W = E qdot and Wdot = E qddot + Edot qdot, the same sums in the same order as the
    matrices' rows (so equal to the bit), and Wdot the time derivative of W along a path."""
    qd, qdd = rng.normal(size=postures.shape), rng.normal(size=postures.shape)
    W, Wd = kinematics.body_rates(postures, qd, qdd)
    E = kinematics.angular_velocity_map(postures)
    Ed = kinematics.angular_velocity_map_rate(postures, qd)
    np.testing.assert_array_equal(W, np.einsum("nab,nb->na", E, qd))
    np.testing.assert_array_equal(
        Wd, np.einsum("nab,nb->na", E, qdd) + np.einsum("nab,nb->na", Ed, qd)
    )
    np.testing.assert_array_equal(kinematics.body_angular_velocity(postures, qd), W)

    # Along q(t) = q + qd t + qdd t^2 / 2 at t = 0: dW/dt by central differences.
    def W_at(t):
        return kinematics.body_angular_velocity(postures + qd * t + 0.5 * qdd * t**2, qd + qdd * t)

    fd = (W_at(H_FD1) - W_at(-H_FD1)) / (2 * H_FD1)
    np.testing.assert_allclose(Wd, fd, rtol=0, atol=ATOL_FD1)


# ---------------------------------------------------------------- muscle geometry


@pytest.fixture
def random_set(rng):
    return random_muscles(rng, N_RANDOM_MUSCLES)


def test_lengths_match_reference(random_set, postures):
    origin, insertion = random_set
    geom = kinematics.muscle_geometry(origin, insertion, postures)
    np.testing.assert_allclose(
        geom.length, lengths_reference(origin, insertion, postures), rtol=0, atol=ATOL_EXACT
    )
    np.testing.assert_allclose(
        geom.insertion_S,
        np.einsum("nab,mb->nma", scipy_R(postures), insertion),
        rtol=0,
        atol=ATOL_EXACT,
    )


def test_moment_arms_match_central_differences_of_length(random_set, postures):
    origin, insertion = random_set
    geom = kinematics.muscle_geometry(origin, insertion, postures)
    eye = np.eye(3)
    for k in range(3):
        fd = (
            lengths_reference(origin, insertion, postures + H_FD1 * eye[k])
            - lengths_reference(origin, insertion, postures - H_FD1 * eye[k])
        ) / (2 * H_FD1)
        np.testing.assert_allclose(
            geom.moment_arm[..., k], fd, rtol=0, atol=ATOL_LEN_FD1, err_msg=f"dL/dq{k}"
        )


def test_length_hessian_matches_central_differences_of_length(random_set, postures):
    origin, insertion = random_set
    geom = kinematics.muscle_geometry(origin, insertion, postures)
    eye = np.eye(3)
    for k in range(3):
        for j in range(3):
            hk, hj = H_FD2 * eye[k], H_FD2 * eye[j]
            L = lambda dq: lengths_reference(origin, insertion, postures + dq)  # noqa: E731
            fd2 = (L(hk + hj) - L(hk - hj) - L(-hk + hj) + L(-hk - hj)) / (4 * H_FD2**2)
            np.testing.assert_allclose(
                geom.hessian[..., k, j], fd2, rtol=0, atol=ATOL_LEN_FD2, err_msg=f"d2L/dq{k}dq{j}"
            )


def test_hessian_can_be_skipped(random_set, postures):
    geom = kinematics.muscle_geometry(*random_set, postures, second_derivatives=False)
    assert geom.hessian is None


def test_body_moment_arms_equal_cross_product(random_set, postures):
    """Moment of 1 N of tension about L5-S1 in T: p_TI x u_T, u_T the unit pull on the trunk
    (from the insertion towards the origin), computed here from scipy's rotation."""
    origin, insertion = random_set
    R = scipy_R(postures)
    u_S = origin[None] - np.einsum("nab,mb->nma", R, insertion)
    u_S /= np.linalg.norm(u_S, axis=-1, keepdims=True)
    u_T = np.einsum("nba,nmb->nma", R, u_S)
    expected = np.cross(insertion[None], u_T)
    geom = kinematics.muscle_geometry(origin, insertion, postures)
    np.testing.assert_allclose(geom.direction_T, u_T, rtol=0, atol=ATOL_EXACT)
    r = kinematics.body_moment_arms(geom.moment_arm, kinematics.angular_velocity_map(postures))
    np.testing.assert_allclose(r, expected, rtol=0, atol=ATOL_EXACT)


def test_sagittal_posterior_muscle_hand_case():
    """O = (-0.05, 0, 0), I = (-0.05, 0.3, 0): a vertical line 5 cm behind the joint.

    By hand at upright: dp/dq0 = e_z x I = (-0.3, -0.05, 0) and u = (0, 1, 0), so
    dL/dq0 = -0.05 m/rad: extension (+q0) shortens it and flexion (-q0) lengthens it, with
    the perpendicular distance 0.05 m as the moment arm. Rotations about X and Y move I
    along Z, perpendicular to the line, so dL/dq1 = dL/dq2 = 0. The moment of 1 N is
    I x (0, -1, 0) = (0, 0, +0.05) N m: +Z, an extensor moment.
    """
    geom = kinematics.muscle_geometry(TINY_ORIGIN_S[:1], TINY_INSERTION_T[:1], np.zeros(3))
    assert geom.length[0, 0] == pytest.approx(0.30, abs=ATOL_EXACT)
    np.testing.assert_allclose(geom.moment_arm[0, 0], [-0.05, 0.0, 0.0], atol=ATOL_EXACT)
    r = kinematics.body_moment_arms(geom.moment_arm, kinematics.angular_velocity_map(np.zeros(3)))
    np.testing.assert_allclose(r[0, 0], [0.0, 0.0, 0.05], atol=ATOL_EXACT)


def test_sagittal_muscle_length_at_finite_flexion_hand_case():
    """Same muscle, flexion theta (q0 = -theta): I goes to (-0.05 c + 0.3 s, 0.05 s + 0.3 c, 0)
    with c, s = cos, sin theta, so L^2 = |I_S|^2 + |O|^2 - 2 I_S . O
    = (0.05^2 + 0.3^2) + 0.05^2 - 2 (0.05^2 c - 0.05 * 0.3 s)."""
    theta = np.deg2rad(40.0)
    c, s = np.cos(theta), np.sin(theta)
    expected = np.sqrt(2 * 0.05**2 + 0.3**2 - 2 * (0.05**2 * c - 0.05 * 0.3 * s))
    geom = kinematics.muscle_geometry(TINY_ORIGIN_S[:1], TINY_INSERTION_T[:1], [-theta, 0, 0])
    assert geom.length[0, 0] == pytest.approx(expected, abs=ATOL_EXACT)
    assert geom.length[0, 0] > 0.30  # flexion stretches an extensor


def test_lateral_muscle_hand_case():
    """Right muscle O = (-0.02, 0, 0.08), I = (-0.02, 0.25, 0.08): right bending (+q1) moves I
    by e_x x I = (0, -0.08, 0.25) per rad, so dL/dq1 = -0.08 (it shortens); its moment per N
    is I x (0, -1, 0) = (+0.08, 0, +0.02): right bending and extension."""
    geom = kinematics.muscle_geometry(TINY_ORIGIN_S[3:], TINY_INSERTION_T[3:], np.zeros(3))
    np.testing.assert_allclose(geom.moment_arm[0, 0], [-0.02, -0.08, 0.0], atol=ATOL_EXACT)
    r = kinematics.body_moment_arms(geom.moment_arm, kinematics.angular_velocity_map(np.zeros(3)))
    np.testing.assert_allclose(r[0, 0], [0.08, 0.0, 0.02], atol=ATOL_EXACT)


MIRROR = np.diag([1.0, 1.0, -1.0])  # reflection through the sagittal plane (Z -> -Z)
MIRROR_Q = np.array([1.0, -1.0, -1.0])  # M Rz(a) Rx(b) Ry(c) M = Rz(a) Rx(-b) Ry(-c)


@settings(deadline=None, max_examples=40)
@given(st.integers(0, 2**32 - 1))
def test_mirrored_pair_has_equal_lengths_at_mirrored_postures(seed):
    """|M R M M p - M o| = |R p - o|: the mirror image of a muscle, at the posture with lateral
    bending and axial rotation negated, has the same length; its moment arms flip with them."""
    rng = np.random.default_rng(seed)
    origin, insertion = random_muscles(rng, 4)
    q = random_postures(rng, 3)
    right = kinematics.muscle_geometry(origin, insertion, q)
    left = kinematics.muscle_geometry(origin @ MIRROR, insertion @ MIRROR, q * MIRROR_Q)
    np.testing.assert_allclose(left.length, right.length, rtol=0, atol=ATOL_EXACT)
    np.testing.assert_allclose(
        left.moment_arm, right.moment_arm * MIRROR_Q, rtol=0, atol=ATOL_EXACT
    )


def test_tiny_model_lateral_pair_is_mirror_symmetric(tiny_model):
    q = np.deg2rad([[-30.0, 10.0, 20.0]])
    geom = kinematics.muscle_geometry(
        tiny_model.muscles.origin_S, tiny_model.muscles.insertion_T, np.vstack([q, q * MIRROR_Q])
    )
    i_l, i_r = tiny_model.muscle_index("lat_l"), tiny_model.muscle_index("lat_r")
    assert geom.length[0, i_l] == pytest.approx(geom.length[1, i_r], abs=ATOL_EXACT)
    assert geom.length[0, i_l] != pytest.approx(
        geom.length[0, i_r], abs=1e-3
    )  # not trivially equal


# ---------------------------------------------------------------- bundled 48-muscle set

# The bundled coordinates are rounded to 10 um, and a few left/right pairs differ by that
# rounding in one coordinate of each attachment: lengths may differ by up to 2e-5 m.
ATOL_MIRROR_DATA = 2.5e-5  # m


def test_trunk48_moment_arms_and_hessian_match_central_differences(trunk48, rng):
    origin, insertion = trunk48.muscles.origin_S, trunk48.muscles.insertion_T
    q = random_postures(rng, 4)
    geom = kinematics.muscle_geometry(origin, insertion, q)
    eye = np.eye(3)
    L = lambda dq: lengths_reference(origin, insertion, q + dq)  # noqa: E731
    for k in range(3):
        fd = (L(H_FD1 * eye[k]) - L(-H_FD1 * eye[k])) / (2 * H_FD1)
        np.testing.assert_allclose(geom.moment_arm[..., k], fd, rtol=0, atol=ATOL_LEN_FD1)
        for j in range(3):
            hk, hj = H_FD2 * eye[k], H_FD2 * eye[j]
            fd2 = (L(hk + hj) - L(hk - hj) - L(-hk + hj) + L(-hk - hj)) / (4 * H_FD2**2)
            np.testing.assert_allclose(geom.hessian[..., k, j], fd2, rtol=0, atol=ATOL_LEN_FD2)


def test_trunk48_left_right_pairs_are_mirror_images(trunk48, rng):
    names = trunk48.muscles.names
    right = [i for i, n in enumerate(names) if n.endswith("_r")]
    left = [names.index(names[i][:-2] + "_l") for i in right]
    assert len(right) == 24
    q = random_postures(rng, 6)
    g_r = kinematics.muscle_geometry(trunk48.muscles.origin_S, trunk48.muscles.insertion_T, q)
    g_l = kinematics.muscle_geometry(
        trunk48.muscles.origin_S, trunk48.muscles.insertion_T, q * MIRROR_Q
    )
    np.testing.assert_allclose(
        g_l.length[:, left], g_r.length[:, right], rtol=0, atol=ATOL_MIRROR_DATA
    )


def test_trunk48_upright_moment_arms_have_anatomical_signs(trunk48):
    """At upright: rectus abdominis and external obliques flex (-Z), longissimus and iliocostalis
    extend (+Z); every right-side muscle bends to the right (+X), every left one to the left."""
    geom = kinematics.muscle_geometry(
        trunk48.muscles.origin_S, trunk48.muscles.insertion_T, np.zeros(3)
    )
    r = kinematics.body_moment_arms(geom.moment_arm, kinematics.angular_velocity_map(np.zeros(3)))[
        0
    ]
    for group, sign in (("RA", -1), ("EO", -1), ("LT", 1), ("IL", 1)):
        assert np.all(sign * r[trunk48.group_mask(group), 2] > 0), group
    sides = np.array(trunk48.muscles.sides)
    assert np.all(r[sides == "r", 0] > 0) and np.all(r[sides == "l", 0] < 0)


def test_bad_posture_shape_is_rejected():
    with pytest.raises(ValueError, match="shape"):
        kinematics.rotation(np.zeros((2, 4)))


def test_body_frame_moment_arms_two_ways(rng):
    # R^T (p x O) / L (the moment of 1 N pulling the trunk towards O) against the
    # generalised force -dL/dq mapped to the body frame by E^-T (paper eq. 4): derived
    # independently, equal at random 3-D postures.
    origin, insertion = random_muscles(rng, 30)
    q = random_postures(rng, 40)
    geom = kinematics.muscle_geometry(origin, insertion, q, second_derivatives=False)
    via_q = kinematics.body_moment_arms(geom.moment_arm, kinematics.angular_velocity_map(q))
    np.testing.assert_allclose(geom.moment_arm_T, via_q, rtol=0, atol=1e-15)
    # The pull direction R^T (O - p) / L, from the points themselves.
    R = kinematics.rotation(q)
    p = np.einsum("nab,mb->nma", R, insertion)
    u = (origin[None] - p) / np.linalg.norm(origin[None] - p, axis=-1, keepdims=True)
    np.testing.assert_allclose(geom.direction_T, np.einsum("nba,nmb->nma", R, u), atol=1e-15)


def test_second_derivatives_added_later_equal_those_computed_at_once(rng):
    origin, insertion = random_muscles(rng, 12)
    q = random_postures(rng, 25)
    first = kinematics.muscle_geometry(origin, insertion, q, second_derivatives=False)
    assert first.hessian is None
    later = kinematics.with_hessian(first, origin, insertion, q)
    at_once = kinematics.muscle_geometry(origin, insertion, q, second_derivatives=True)
    np.testing.assert_array_equal(later.hessian, at_once.hessian)
    assert kinematics.with_hessian(later, origin, insertion, q) is later


def test_rotation_closed_form_equals_the_product_of_elementary_rotations(rng):
    q = random_postures(rng, 200)
    Rz, Rx, Ry = (kinematics._axis_rotation(ax, q[:, k], 0) for k, ax in enumerate((2, 0, 1)))
    np.testing.assert_allclose(kinematics.rotation(q), Rz @ Rx @ Ry, rtol=0, atol=1e-15)
    np.testing.assert_allclose(kinematics.rotation(q), scipy_R(q), rtol=0, atol=1e-15)


def test_pull_sum_equals_the_sum_of_forces_along_the_directions(rng):
    origin, insertion = random_muscles(rng, 20)
    q = random_postures(rng, 30)
    geom = kinematics.muscle_geometry(origin, insertion, q, second_derivatives=False)
    force = rng.uniform(0.0, 800.0, size=(30, 20))
    expected = np.einsum("nm,nma->na", force, geom.direction_T)
    np.testing.assert_allclose(geom.pull_T(force), expected, rtol=0, atol=1e-11)


def test_moment_arm_rows_are_contiguous(rng):
    # The per-frame contractions over muscles (A_eq, the QP) rely on this layout.
    origin, insertion = random_muscles(rng, 7)
    geom = kinematics.muscle_geometry(origin, insertion, random_postures(rng, 5))
    assert np.swapaxes(geom.moment_arm_T, 1, 2).flags.c_contiguous


def test_spatial_axes_are_the_angular_velocity_map_in_the_ground_frame():
    """dR/dq_k = [a_k]x R with a_k = R E[:, k]: checked against central differences of R."""
    q = np.random.default_rng(5).uniform(-1.2, 1.2, size=(7, 3))
    a = kinematics.spatial_axes(q)
    R, E = kinematics.rotation(q), kinematics.angular_velocity_map(q)
    np.testing.assert_allclose(a, np.swapaxes(R @ E, 1, 2), atol=1e-15)
    h = 1e-6
    for k in range(3):
        dq = np.zeros(3)
        dq[k] = h
        dR = (kinematics.rotation(q + dq) - kinematics.rotation(q - dq)) / (2 * h)
        skew = np.zeros((7, 3, 3))
        x, y, z = a[:, k, 0], a[:, k, 1], a[:, k, 2]
        skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -z, y, -x
        skew -= np.swapaxes(skew, 1, 2)
        np.testing.assert_allclose(dR, skew @ R, atol=1e-9)
