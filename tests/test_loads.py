"""L5-S1 joint load (compression and shear), against hand statics and Newton's law in S.

Sign rules (dynamics.JointLoad): compression along -Y_T is positive when the trunk presses
down on the sacrum; anterior shear along +X_T is positive when the trunk pushes the sacrum
forward. Hand derivation in pure flexion theta = -q0, static, no muscles: the sacrum holds
the trunk up with R_j = -m g_T = m g (sin q0, cos q0, 0), so compression = m g cos theta
and the trunk pushes the sacrum along +X_T with m g sin theta (anterior shear > 0).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from spinestab.conventions import GRAVITY
from spinestab.mechanics import dynamics, kinematics
from spinestab.mechanics.model import TrunkBody

pytestmark = pytest.mark.usefixtures("strict_fp")

BODY = TrunkBody()
M, D = 350.0 / GRAVITY, 0.35
# Closed-form loads of O(100-1000) N: round-off only.
ATOL_FORCE = 1e-9  # N
# COM acceleration by a second central difference in time, h = 1e-4 s: truncation
# ~h^2 |c''''| / 12 ~ 1e-8 |c''''| (|c''''| ~ d |W|^4 ~ 50 m/s^4), round-off
# ~eps |c| / h^2 ~ 1e-8 m/s^2; times m ~ 36 kg.
H_TIME = 1e-4
ATOL_NEWTON = 1e-4  # N
ZERO = np.zeros((1, 3))


def load(q, qd=ZERO, qdd=ZERO, muscle_force_T=ZERO, body=BODY):
    return dynamics.joint_load(
        body, np.atleast_2d(q), np.atleast_2d(qd), np.atleast_2d(qdd), np.atleast_2d(muscle_force_T)
    )


def test_upright_static_without_muscles_carries_body_weight():
    jl = load(ZERO)
    assert jl.compression[0] == pytest.approx(350.0, abs=ATOL_FORCE)
    assert jl.shear_anterior[0] == pytest.approx(0.0, abs=ATOL_FORCE)
    assert jl.shear_right[0] == pytest.approx(0.0, abs=ATOL_FORCE)


@pytest.mark.parametrize("theta_deg", [20.0, 60.0])
def test_static_flexion_without_muscles(theta_deg):
    th = np.deg2rad(theta_deg)
    jl = load([-th, 0.0, 0.0])
    assert jl.compression[0] == pytest.approx(350.0 * np.cos(th), abs=ATOL_FORCE)
    assert jl.shear_anterior[0] == pytest.approx(350.0 * np.sin(th), abs=ATOL_FORCE)
    assert jl.shear_right[0] == pytest.approx(0.0, abs=ATOL_FORCE)


def test_static_right_bending_gives_rightward_shear():
    """Right bending phi about X tilts the trunk Y axis towards +Z_S; gravity then has a
    component m g sin phi along +Z_T, which the trunk passes on to the sacrum."""
    ph = np.deg2rad(25.0)
    jl = load([0.0, ph, 0.0])
    assert jl.compression[0] == pytest.approx(350.0 * np.cos(ph), abs=ATOL_FORCE)
    assert jl.shear_right[0] == pytest.approx(350.0 * np.sin(ph), abs=ATOL_FORCE)
    assert jl.shear_anterior[0] == pytest.approx(0.0, abs=ATOL_FORCE)


def test_vertical_muscle_pull_adds_to_compression(tiny_model):
    """A vertical muscle pulls the trunk straight down (unit pull (0, -1, 0) at upright), so
    its tension F adds F to the compression and nothing to the shear."""
    F = 800.0
    geom = kinematics.muscle_geometry(
        tiny_model.muscles.origin_S, tiny_model.muscles.insertion_T, ZERO
    )
    i = tiny_model.muscle_index("ext_mid")
    np.testing.assert_allclose(geom.direction_T[0, i], [0.0, -1.0, 0.0], atol=1e-15)
    jl = load(ZERO, muscle_force_T=F * geom.direction_T[:, i])
    assert jl.compression[0] == pytest.approx(350.0 + F, abs=ATOL_FORCE)
    assert jl.shear_anterior[0] == pytest.approx(0.0, abs=ATOL_FORCE)


def test_oblique_muscle_pull_adds_its_components():
    """A pull u = (0.6, -0.8, 0) on the trunk (forward and down) of F: compression + 0.8 F, and
    the sacrum must hold the trunk back, i.e. the trunk pushes it forward: shear + 0.6 F."""
    F = 500.0
    jl = load(ZERO, muscle_force_T=[[0.6 * F, -0.8 * F, 0.0]])
    assert jl.compression[0] == pytest.approx(350.0 + 0.8 * F, abs=ATOL_FORCE)
    assert jl.shear_anterior[0] == pytest.approx(0.6 * F, abs=ATOL_FORCE)


@pytest.mark.parametrize("omega", [1.0, 2.094])
def test_centripetal_inertia_lowers_compression(omega):
    """Upright, spinning at omega about Z with no angular acceleration: the COM accelerates
    towards the joint by omega^2 d, so the sacrum pushes up less: C = m g - m omega^2 d."""
    jl = load(ZERO, qd=[[omega, 0.0, 0.0]])
    assert jl.compression[0] == pytest.approx(350.0 - M * omega**2 * D, abs=ATOL_FORCE)
    assert jl.shear_anterior[0] == pytest.approx(0.0, abs=ATOL_FORCE)


def test_tangential_inertia_adds_anterior_shear():
    """Upright, extension acceleration alpha = q0'': the COM accelerates backwards by alpha d,
    so the sacrum pushes the trunk backwards and the trunk pushes it forwards by m alpha d."""
    alpha = 6.58
    jl = load(ZERO, qdd=[[alpha, 0.0, 0.0]])
    assert jl.shear_anterior[0] == pytest.approx(M * alpha * D, abs=ATOL_FORCE)
    assert jl.compression[0] == pytest.approx(350.0, abs=ATOL_FORCE)


def test_joint_load_obeys_newton_in_pelvis_frame(rng):
    """Along a 3-D path q(t), the sacrum force on the trunk in S must equal
    m a_com - m g - sum F u, with a_com from second differences of R(q(t)) c (scipy R)."""
    body = TrunkBody(com_T=np.array([0.03, 0.35, -0.02]))
    q0, qd0, qdd0 = rng.normal(scale=0.4, size=3), rng.normal(size=3), rng.normal(size=3)
    pull_T = rng.normal(scale=200.0, size=3)

    def com_S(t):
        q = q0 + qd0 * t + 0.5 * qdd0 * t**2
        return Rotation.from_euler("ZXY", q).as_matrix() @ body.com_T

    a_com = (com_S(H_TIME) - 2 * com_S(0.0) + com_S(-H_TIME)) / H_TIME**2
    R = Rotation.from_euler("ZXY", q0).as_matrix()
    reaction_S = body.mass * a_com - body.mass * GRAVITY * np.array([0.0, -1.0, 0.0]) - R @ pull_T
    reaction_T = R.T @ reaction_S
    jl = load(q0, qd0, qdd0, pull_T, body=body)
    assert jl.compression[0] == pytest.approx(reaction_T[1], abs=ATOL_NEWTON)
    assert jl.shear_anterior[0] == pytest.approx(-reaction_T[0], abs=ATOL_NEWTON)
    assert jl.shear_right[0] == pytest.approx(-reaction_T[2], abs=ATOL_NEWTON)
