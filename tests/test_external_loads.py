"""External loads (mechanics.loads): held masses and point forces in the inverse dynamics,
the static optimisation, the joint load and the stiffness, against hand statics, the
merged rigid body and central finite differences."""

from __future__ import annotations

import numpy as np
import pytest

from spinestab.conventions import GRAVITY, from_clinical_deg
from spinestab.errors import InputError
from spinestab.forward.simulate import simulate_moment
from spinestab.mechanics import dynamics, kinematics
from spinestab.mechanics.loads import (
    HeldMass,
    Loads,
    PointForce,
    evaluate_loads,
    load_potential_hessian,
    load_stiffness,
    loaded_body,
    loaded_model,
    posture_moment,
)
from spinestab.mechanics.motion import Motion, point_to_point
from spinestab.mechanics.problem import evaluate_motion
from spinestab.mechanics.stability import StiffnessModel, affine_terms, energy_terms
from spinestab.optimize.static import static_optimization

pytestmark = pytest.mark.usefixtures("strict_fp")

#: Central differences of smooth trigonometric functions, h = 1e-6 rad: truncation
#: ~h^2 |f'''| / 6 ~ 1e-11 N·m for moments of ~100 N·m, round-off ~eps |f| / h ~ 1e-8.
H_FD = 1e-6
ATOL_FD = 1e-6  # N·m/rad
ATOL_EXACT = 1e-9  # N, N·m: closed forms of O(100-1000), round-off only


def static_motion(angles_deg, n=3):
    q = np.tile(from_clinical_deg(angles_deg), (n, 1))
    return Motion(time=np.arange(n) * 0.01, q=q, qd=np.zeros((n, 3)), qdd=np.zeros((n, 3)))


def random_loads(rng, n_times=5):
    t = np.linspace(0.0, 1.0, n_times)
    return Loads(
        masses=(
            HeldMass(7.0, rng.normal(0, 0.2, 3), "ground", "box"),
            HeldMass(3.0, rng.normal(0, 0.2, 3), "trunk", "bag"),
        ),
        forces=(
            PointForce(rng.normal(0, 0.2, 3), rng.normal(0, 80, (n_times, 3)), t, "ground", "pull"),
            PointForce(rng.normal(0, 0.2, 3), rng.normal(0, 50, 3), None, "ground", "push"),
            PointForce(rng.normal(0, 0.2, 3), rng.normal(0, 50, 3), None, "trunk", "harness"),
        ),
        moment_T=rng.normal(0, 10, 3),
    )


def test_ground_mass_in_flexion_adds_weight_times_horizontal_distance(trunk48):
    # 15 kg held 0.40 m in front of L5-S1 (ground frame) at 40 deg flexion: the muscles must
    # add m g x = 15 * 9.81 * 0.40 = 58.86 N·m of extension (+Z), whatever the height.
    motion = static_motion([40.0, 0.0, 0.0])
    base = static_optimization(trunk48, motion)
    for height in (-0.2, 0.0, 0.3):
        loads = Loads(masses=(HeldMass(15.0, [0.40, height, 0.0], "ground"),))
        res = static_optimization(trunk48, motion, loads=loads)
        extra = res.frames.required_moment_T - base.frames.required_moment_T
        np.testing.assert_allclose(extra, [[0.0, 0.0, 15 * GRAVITY * 0.40]] * 3, atol=ATOL_EXACT)


def test_load_above_the_joint_adds_its_weight_to_compression_only(trunk48):
    # A mass right above L5-S1 at upright has no moment: the same activations, and the
    # compression grows by exactly m g, in either frame.
    motion = static_motion([0.0, 0.0, 0.0])
    base = static_optimization(trunk48, motion)
    for frame in ("ground", "trunk"):
        loads = Loads(masses=(HeldMass(10.0, [0.0, 0.3, 0.0], frame),))
        res = static_optimization(trunk48, motion, loads=loads)
        np.testing.assert_allclose(res.activation, base.activation, atol=1e-9)
        np.testing.assert_allclose(
            res.joint_load.compression - base.joint_load.compression, 10 * GRAVITY, atol=1e-6
        )
        np.testing.assert_allclose(res.joint_load.shear_anterior, base.joint_load.shear_anterior)


def test_trunk_mass_equals_ground_mass_at_the_same_place_when_static(trunk48):
    motion = static_motion([35.0, 10.0, -15.0])
    p_T = np.array([0.35, 0.15, 0.05])
    p_S = kinematics.rotation(motion.q[:1])[0] @ p_T
    a = static_optimization(trunk48, motion, loads=Loads(masses=(HeldMass(12.0, p_T, "trunk"),)))
    b = static_optimization(trunk48, motion, loads=Loads(masses=(HeldMass(12.0, p_S, "ground"),)))
    np.testing.assert_allclose(a.frames.required_moment_T, b.frames.required_moment_T, atol=1e-9)
    np.testing.assert_allclose(a.joint_load.compression, b.joint_load.compression, atol=1e-6)
    np.testing.assert_allclose(a.joint_load.shear_anterior, b.joint_load.shear_anterior, atol=1e-6)
    np.testing.assert_allclose(a.joint_load.shear_right, b.joint_load.shear_right, atol=1e-6)
    assert a.model.body.mass == pytest.approx(trunk48.body.mass + 12.0)
    assert b.model.body.mass == trunk48.body.mass


def test_a_loaded_model_given_its_loads_again_holds_each_mass_once(trunk48):
    """The result's model holds the trunk-frame masses: passing it with the same loads to
    the next analysis (as ``stable_static_optimization(result.model, ...)`` might) must not
    merge them again (the trunk was 10 kg heavier for every such call), and passing it with
    other held masses is refused, naming both."""
    motion = static_motion([30.0, 0.0, 0.0])
    loads = Loads(masses=(HeldMass(10.0, [0.35, 0.2, 0.0], "trunk", "box"),))
    first = static_optimization(trunk48, motion, loads=loads)
    again = static_optimization(first.model, motion, loads=loads)
    assert again.model.body.mass == first.model.body.mass == pytest.approx(trunk48.body.mass + 10)
    np.testing.assert_array_equal(again.activation, first.activation)
    other = Loads(masses=(HeldMass(5.0, [0.35, 0.2, 0.0], "trunk", "bag"),))
    with pytest.raises(InputError, match=r"already holds the masses 'box' \(10 kg\).*'bag'"):
        static_optimization(first.model, motion, loads=other)


def test_inverse_dynamics_refuses_loads_whose_masses_are_not_in_the_model(trunk48):
    """``evaluate_motion`` takes the trunk-frame masses from the model's body; given them in
    ``loads`` with a model that does not hold them it left them out without a word (at 30
    deg flexion a 10 kg mass 0.35 m in front: 50.9 N·m missing). It must refuse, and take a
    model that holds them."""
    motion = static_motion([30.0, 0.0, 0.0])
    loads = Loads(masses=(HeldMass(10.0, [0.35, 0.2, 0.0], "trunk", "box"),))
    with pytest.raises(InputError, match=r"evaluate_motion: .*'box' \(10 kg\).*holds none"):
        evaluate_motion(trunk48, motion, loads=loads)
    frames = evaluate_motion(loaded_model(trunk48, loads), motion, loads=loads)
    bare = evaluate_motion(trunk48, motion)
    lever = kinematics.rotation(motion.q[:1])[0] @ np.array([0.35, 0.2, 0.0])
    np.testing.assert_allclose(
        np.abs(frames.required_moment_T - bare.required_moment_T)[:, 2],
        10.0 * GRAVITY * abs(lever[0]),
        rtol=1e-12,
    )


def test_loaded_body_is_the_rigid_union(rng):
    body = dynamics.TrunkBody()
    loads = Loads(
        masses=(HeldMass(4.0, [0.3, 0.2, 0.1], "trunk"), HeldMass(6.0, [0.2, 0.4, -0.1], "trunk"))
    )
    lb = loaded_body(body, loads)
    q = rng.uniform(-0.6, 0.6, (10, 3))
    qd = rng.normal(0, 1.0, (10, 3))
    qdd = rng.normal(0, 3.0, (10, 3))
    # Gravity moments add; Euler's equation of the union is the sum of the parts'.
    g = dynamics.gravity_moment(body, q)
    W = dynamics.body_velocity(q, qd)
    Wd = dynamics.body_acceleration(q, qd, qdd)
    R = kinematics.rotation(q)
    g_T = np.einsum("nba,b->na", R, [0.0, -GRAVITY, 0.0])
    for lm in loads.masses:
        g = g + lm.mass * np.cross(lm.position, g_T)
    # Each particle needs p x m (a_p - g) about J, a_p its acceleration in T.
    total_tau = dynamics.required_muscle_moment(body, q, qd, qdd)
    for lm in loads.masses:
        p = lm.position
        a_p = np.cross(Wd, p) + np.cross(W, np.cross(W, p))
        total_tau = total_tau + lm.mass * np.cross(p, a_p) - lm.mass * np.cross(p, g_T)
    np.testing.assert_allclose(dynamics.gravity_moment(lb, q), g, atol=1e-10)
    np.testing.assert_allclose(
        dynamics.required_muscle_moment(lb, q, qd, qdd), total_tau, atol=1e-10
    )


def _moment(loads, q, t):
    return evaluate_loads(loads, q, t).moment_T


def test_load_stiffness_matches_finite_differences(rng):
    loads = random_loads(rng)
    q = rng.uniform(-0.7, 0.7, (6, 3))
    t = rng.uniform(0.0, 1.0, 6)
    K = load_stiffness(evaluate_loads(loads, q, t), q, geometric=True)
    fd = np.empty_like(K)
    for j in range(3):
        dq = np.zeros(3)
        dq[j] = H_FD
        fd[:, :, j] = -(_moment(loads, q + dq, t) - _moment(loads, q - dq, t)) / (2 * H_FD)
    np.testing.assert_allclose(K, fd, atol=ATOL_FD)
    assert np.abs(K).max() > 1.0  # the test has something to check


def test_force_potential_hessian_matches_finite_differences_and_the_exact_stiffness(rng):
    # Ground-direction point forces only: U = -sum F_S . (R p) is their potential.
    t = np.linspace(0.0, 1.0, 4)
    loads = Loads(
        forces=(
            PointForce([0.3, 0.2, 0.1], rng.normal(0, 80, (4, 3)), t, "ground"),
            PointForce([-0.1, 0.4, -0.2], [20.0, -60.0, 10.0], None, "ground"),
        )
    )
    q = rng.uniform(-0.7, 0.7, (5, 3))
    tt = rng.uniform(0.0, 1.0, 5)
    frames = evaluate_loads(loads, q, tt)
    forces = np.stack([pf.at(tt) for pf in loads.forces], 1)  # (n, k, 3)
    points = np.stack([pf.point_T for pf in loads.forces])

    def U(qq):
        R = kinematics.rotation(qq)
        return -np.einsum("nkd,ndb,kb->n", forces, R, points)

    H = load_potential_hessian(frames, q)
    fd = np.empty_like(H)
    h = 1e-4  # second differences: truncation ~h^2 |U''''| / 12 ~ 1e-8 N·m
    for k in range(3):
        for j in range(3):
            ek, ej = np.eye(3)[k] * h, np.eye(3)[j] * h
            fd[:, k, j] = (U(q + ek + ej) - U(q + ek - ej) - U(q - ek + ej) + U(q - ek - ej)) / (
                4 * h * h
            )
    np.testing.assert_allclose(H, fd, atol=1e-5)
    np.testing.assert_allclose(H, np.swapaxes(H, 1, 2), atol=1e-12)
    # As for gravity: H = E^T K_exact - [dE_j^T tau]_j (the frame-rotation term removed).
    E = kinematics.angular_velocity_map(q)
    dE = kinematics.angular_velocity_map_derivatives(q)
    K = load_stiffness(frames, q, geometric=True)
    tau = posture_moment(frames, q)
    C = np.einsum("njba,nb->naj", dE, tau)
    np.testing.assert_allclose(np.swapaxes(E, 1, 2) @ K - C, H, atol=1e-9)
    # Without the geometric term the q-form stiffness is exactly the symmetric Hessian.
    Kp = load_stiffness(frames, q, geometric=False)
    np.testing.assert_allclose(np.swapaxes(E, 1, 2) @ Kp, H, atol=1e-9)


def test_follower_force_has_no_stiffness_and_a_constant_moment(rng):
    loads = Loads(forces=(PointForce([0.3, 0.3, 0.0], [0.0, -100.0, 20.0], None, "trunk"),))
    q = rng.uniform(-0.7, 0.7, (4, 3))
    frames = evaluate_loads(loads, q, np.zeros(4))
    np.testing.assert_allclose(frames.moment_T, [np.cross([0.3, 0.3, 0.0], [0, -100, 20])] * 4)
    assert np.abs(load_stiffness(frames, q)).max() == 0.0


def test_stability_terms_include_the_load_stiffness(trunk48, rng):
    motion = point_to_point(
        np.zeros(3), from_clinical_deg([40.0, 10.0, 5.0]), duration=0.5, rate_hz=50.0
    )
    loads = Loads(
        masses=(HeldMass(8.0, [0.4, 0.0, 0.1], "ground"),),
        forces=(PointForce([0.3, 0.25, 0.0], [30.0, -80.0, 0.0], None, "ground"),),
    )
    res = static_optimization(trunk48, motion, loads=loads)
    base = static_optimization(trunk48, motion)
    for geometric in (True, False):
        sm = StiffnessModel(geometric=geometric)
        # The muscle part of K0 depends on the frames' passive forces, equal in both runs.
        dK = affine_terms(trunk48, res.frames, sm).K0 - affine_terms(trunk48, base.frames, sm).K0
        np.testing.assert_allclose(
            dK, load_stiffness(res.frames.loads, motion.q, geometric=geometric), atol=1e-9
        )
    H = energy_terms(trunk48, res.frames, StiffnessModel()).H0
    assert np.all(np.isfinite(H))


def test_static_optimisation_with_loads_balances_the_moment(trunk48):
    motion = point_to_point(
        np.zeros(3), from_clinical_deg([40.0, 0.0, 0.0]), duration=1.0, rate_hz=100.0
    )
    t = np.array([0.0, 0.5, 1.0])
    loads = Loads(
        masses=(HeldMass(2.0, [0.35, 0.1, 0.0], "trunk"),),
        forces=(PointForce([0.3, 0.3, 0.0], [[0, 0, 0], [0, -20, 0], [0, -30, 0]], t, "ground"),),
    )
    res = static_optimization(trunk48, motion, loads=loads)
    assert res.feasible
    lm = loaded_model(trunk48, loads)
    required = dynamics.required_muscle_moment(
        lm.body, motion.q, motion.qd, motion.qdd, res.frames.loads.moment_T
    )
    np.testing.assert_allclose(res.frames.required_moment_T, required, atol=1e-12)
    np.testing.assert_allclose(res.muscle_moment, required, atol=1e-6)


def test_inverse_then_forward_round_trip_with_loads(trunk48):
    # The muscle moment from inverse dynamics with a held mass (in the body) and a
    # time-varying follower force, fed back to the forward dynamics of the loaded body
    # with the same external moment, reproduces the motion (second order in the step).
    t_prof = np.array([0.0, 0.4, 1.0])
    loads = Loads(
        masses=(HeldMass(15.0, [0.3064, 0.2571, 0.0], "trunk"),),
        forces=(
            PointForce(
                [0.2, 0.35, 0.0], [[0, 0, 0], [40.0, -20.0, 10.0], [0, 0, 0]], t_prof, "trunk"
            ),
        ),
    )
    model = loaded_model(trunk48, loads)
    errors = []
    for rate in (250, 500):
        motion = point_to_point(
            np.zeros(3), from_clinical_deg([40.0, 10.0, -10.0]), duration=1.0, rate_hz=rate
        )
        ext = evaluate_loads(loads, motion.q, motion.time).moment_T
        tau = dynamics.required_muscle_moment(model.body, motion.q, motion.qd, motion.qdd, ext)
        q, _ = simulate_moment(model, motion, tau + ext)
        errors.append(np.abs(q - motion.q).max())
    assert errors[1] < 2e-4
    assert errors[0] / errors[1] > 3.0


def test_force_profile_interpolates_and_refuses_times_outside():
    pf = PointForce([0, 0, 0], [[0, 0, 0], [10, 20, 30]], [0.0, 2.0], "ground")
    np.testing.assert_allclose(pf.at([0.5, 1.0]), [[2.5, 5, 7.5], [5, 10, 15]])
    with pytest.raises(ValueError, match="covers"):
        pf.at([2.5])
    with pytest.raises(ValueError, match="increase"):
        PointForce([0, 0, 0], [[0, 0, 0], [1, 1, 1]], [1.0, 1.0])
    with pytest.raises(ValueError, match="mass"):
        HeldMass(0.0, [0, 0, 0])
    with pytest.raises(ValueError, match="frame"):
        HeldMass(1.0, [0, 0, 0], "pelvis")


# --------------------------------------------------------------------------- forward runs


def test_schedule_columns_give_the_load_moment_at_any_posture(rng):
    # The integrator's external moment at an actual posture q_a (not the desired one) is
    # the loads' moment evaluated at q_a: the posture-dependent part is recomputed.
    from spinestab.forward.engine import applied_moment, load_columns
    from spinestab.mechanics.problem import evaluate_motion

    loads = random_loads(rng)
    motion = point_to_point(
        np.zeros(3), from_clinical_deg([30.0, 10.0, -10.0]), duration=1.0, rate_hz=20.0
    )
    model = loaded_model(_tiny(), loads)
    frames = evaluate_motion(model, motion, loads=loads, second_derivatives=False)
    cols = load_columns(frames)
    assert cols.shape == (motion.n_frames, 15)
    q_actual = motion.q + rng.normal(0, 0.2, motion.q.shape)
    R = kinematics.rotation(q_actual)
    got = np.stack([applied_moment(cols[k], R[k : k + 1])[0] for k in range(motion.n_frames)])
    want = evaluate_loads(loads, q_actual, motion.time).moment_T
    np.testing.assert_allclose(got, want, atol=1e-10)
    np.testing.assert_allclose(
        frames.loads.force_at(q_actual), evaluate_loads(loads, q_actual, motion.time).force_T
    )


def _tiny():
    from tests.conftest import tiny_muscle_set

    from spinestab.mechanics.model import ModelSpec, build_model

    return build_model(ModelSpec(muscles=tiny_muscle_set()))


def _strong(trunk48):
    # 1 MPa: the bundled set at 0.55 MPa has almost no extension reserve on the paper task.
    return trunk48.replace(params={"specific_tension": 1.0e6})


@pytest.fixture(scope="module")
def loaded_so(trunk48):
    motion = point_to_point(
        np.zeros(3), from_clinical_deg([40.0, 10.0, -10.0]), duration=0.6, rate_hz=500.0
    )
    t = np.array([0.0, 0.3, 0.6])
    loads = Loads(
        masses=(
            HeldMass(6.0, [0.30, 0.25, 0.05], "trunk", "box"),
            HeldMass(3.0, [0.35, 0.10, 0.0], "ground", "still"),
        ),
        forces=(
            PointForce([0.25, 0.30, -0.05], [[0, 0, 0], [20, -40, 10], [0, -20, 0]], t, "ground"),
            PointForce([0.10, 0.35, 0.0], [5.0, -10.0, 0.0], None, "trunk"),
        ),
    )
    so = static_optimization(_strong(trunk48), motion, loads=loads)
    assert so.feasible
    return so


def test_open_loop_forward_run_with_loads_follows_the_motion(loaded_so):
    from spinestab.forward.simulate import simulate

    res = simulate(loaded_so.model, loaded_so)
    m = res.measures_deg()
    assert m["end_position_error_deg"] < 0.01  # as without loads (test_simulate: drift)
    # Along the (nearly) desired motion, the L5-S1 load equals the feed-forward's, loads
    # included (their force enters both).
    np.testing.assert_allclose(
        res.joint_load.compression, loaded_so.joint_load.compression, atol=1.0
    )
    np.testing.assert_allclose(
        res.joint_load.shear_anterior, loaded_so.joint_load.shear_anterior, atol=1.0
    )


def test_engines_agree_with_posture_dependent_loads(loaded_so):
    from spinestab.forward.perturbation import Perturbation
    from spinestab.forward.reflex import reflex_gains
    from spinestab.forward.simulate import simulate

    model = loaded_so.model
    kw = dict(
        reflex=reflex_gains(model, gain=300.0),
        perturbation=Perturbation(magnitude=40.0, onset=0.1, duration=0.07),
    )
    ref = simulate(model, loaded_so, engine="numpy", **kw)
    fast = simulate(model, loaded_so, engine="numba", **kw)
    assert np.abs(ref.q - loaded_so.motion.q).max() > 0.01  # off the desired motion
    for name in ("q", "qd", "qdd", "force"):
        a, b = getattr(ref, name), getattr(fast, name)
        np.testing.assert_allclose(b, a, rtol=0, atol=1e-11 * max(1.0, np.abs(a).max()))
    np.testing.assert_allclose(
        fast.joint_load.compression, ref.joint_load.compression, rtol=0, atol=1e-8
    )


# --------------------------------------------------------------------------- stability


def test_gravity_stiffness_of_held_masses_by_hand(trunk48):
    # Upright, flexion axis (Z): a mass m carried 0.30 m above L5-S1 is an inverted pendulum,
    # K_zz = -m g 0.30 more; the same mass held still in space (ground frame) adds nothing
    # in the sagittal plane (its moment is fixed in S and Z_T = Z_S in flexion).
    motion = static_motion([0.0, 0.0, 0.0])
    sm = StiffnessModel(geometric=True)
    base = affine_terms(trunk48, static_optimization(trunk48, motion).frames, sm).K0
    for frame, expected in (("trunk", -8.0 * GRAVITY * 0.30), ("ground", 0.0)):
        loads = Loads(masses=(HeldMass(8.0, [0.0, 0.30, 0.0], frame),))
        res = static_optimization(trunk48, motion, loads=loads)
        K0 = affine_terms(res.model, res.frames, sm).K0
        assert K0[0, 2, 0] - base[0, 2, 0] == pytest.approx(expected, abs=1e-9)


def test_stability_constrained_optimisation_with_loads(trunk48):
    from spinestab.optimize.static import StabilityConstraint, stable_static_optimization

    motion = static_motion([30.0, 5.0, 0.0], n=4)
    loads = Loads(
        masses=(
            HeldMass(4.0, [0.30, 0.20, 0.0], "trunk"),
            HeldMass(3.0, [0.35, 0.05, 0.0], "ground"),
        ),
        forces=(PointForce([0.3, 0.3, 0.0], [0.0, -20.0, 0.0], None, "ground"),),
    )
    res = stable_static_optimization(
        _strong(trunk48), motion, constraint=StabilityConstraint(margin=5.0), loads=loads
    )
    assert res.feasible
    assert res.stable.model.body.mass == pytest.approx(trunk48.body.mass + 4.0)
    # The certified energy stiffness includes the loads: recomputed from the loaded frames.
    H = energy_terms(res.stable.model, res.stable.frames, StabilityConstraint().stiffness)
    Hs = H.matrix(res.stable.activation)
    assert np.linalg.eigvalsh(Hs)[:, 0].min() >= 5.0 - 1e-6
    np.testing.assert_allclose(
        res.stable.muscle_moment, res.stable.frames.required_moment_T, atol=1e-5
    )


def test_energy_stiffness_of_ground_direction_forces_is_their_potential_hessian(trunk48):
    # Conservative loads enter the energy criterion exactly as gravity does: the change of
    # H0 is the Hessian of their potential, with or without the geometric term.
    motion = point_to_point(
        np.zeros(3), from_clinical_deg([35.0, -10.0, 15.0]), duration=0.5, rate_hz=40.0
    )
    loads = Loads(
        forces=(
            PointForce([0.3, 0.25, 0.1], [30.0, -80.0, 20.0], None, "ground"),
            PointForce([0.1, 0.4, -0.1], [-10.0, -40.0, 0.0], None, "ground"),
        )
    )
    res = static_optimization(trunk48, motion, loads=loads)
    base = static_optimization(trunk48, motion)
    H = load_potential_hessian(res.frames.loads, motion.q)
    for geometric in (True, False):
        sm = StiffnessModel(geometric=geometric, velocity=False)
        dH = energy_terms(trunk48, res.frames, sm).H0 - energy_terms(trunk48, base.frames, sm).H0
        np.testing.assert_allclose(dH, H, atol=1e-9)
    assert np.abs(H).max() > 1.0
