"""Forward dynamics with delayed reflexes: kernels, energy, round trip, drift, convergence,
perturbations and the paper's Case 2-3 trends (as trends: the anatomy differs)."""

from __future__ import annotations

import ast
import dataclasses
import gc
import importlib
from pathlib import Path

import numpy as np
import pytest
from scipy.integrate import quad

import spinestab as ss
from conftest import kernel_signatures
from spinestab.forward.engine import IntegratorOptions, Plant, _forces, _geometry
from spinestab.forward.measures import ErrorMeasures, error_measures
from spinestab.forward.perturbation import Perturbation, shape_value, step_average
from spinestab.forward.reflex import reflex_gains
from spinestab.forward.simulate import simulate, simulate_moment
from spinestab.forward.sweep import SweepSpec, sweep
from spinestab.mechanics import dynamics, kinematics
from spinestab.mechanics.muscle import muscle_state, passive_force
from spinestab.mechanics.stability import StiffnessModel
from spinestab.optimize.static import StabilityConstraint, stable_static_optimization

RAD = np.pi / 180.0
#: Kernel vs reference implementation: the same formulas in another order.
RTOL_KERNEL = 1e-12
#: numba vs numpy engine, relative to the largest value of each output over the run: the
#: same arithmetic in another order (sums over muscles, 3x3 solves); measured <= 3e-14.
RTOL_ENGINE = 1e-12
ENGINES = ("numba", "numpy")
#: Drift of the open-loop (g = 0) run without perturbation, paper motion at 1 kHz: measured
#: 0.0011 deg (a_ff interpolated linearly between samples, O(dt^2), grown by the unstable
#: open-loop trunk); bound with a factor ~10 of headroom.
DRIFT_TOL_DEG = 0.01
#: Step halving (500 Hz -> 1 kHz RK4 steps) changes Case 2 end errors by 5e-5 deg, 5e-5 deg/s.
CONVERGENCE_TOL = 1e-3


def paper_task(rate_hz):
    return ss.point_to_point(
        [0, 0, 0], ss.from_clinical_deg([60, 0, 0]), duration=1.0, rate_hz=rate_hz
    )


@pytest.fixture(scope="module")
def so_1k(trunk48):
    return ss.static_optimization(trunk48, paper_task(1000))


@pytest.fixture(scope="module")
def so_500(trunk48):
    return ss.static_optimization(trunk48, paper_task(500))


def test_geometry_kernel_matches_kinematics(trunk48):
    rng = np.random.default_rng(1)
    q = rng.uniform(-0.6, 0.6, (5, 3))
    qd = rng.uniform(-2.0, 2.0, (5, 3))
    plant = Plant.from_model(trunk48)
    R, L, Ldot, n_S, p = _geometry(plant, q, qd)
    geom = kinematics.muscle_geometry(
        trunk48.muscles.origin_S, trunk48.muscles.insertion_T, q, second_derivatives=False
    )
    np.testing.assert_allclose(R, kinematics.rotation(q), rtol=RTOL_KERNEL, atol=1e-14)
    np.testing.assert_allclose(L, geom.length, rtol=RTOL_KERNEL)
    np.testing.assert_allclose(
        Ldot, np.einsum("nmk,nk->nm", geom.moment_arm, qd), rtol=1e-10, atol=1e-14
    )
    F = rng.uniform(0, 500, (5, trunk48.n_muscles))
    tau_T = np.einsum("bji,bj->bi", R, (n_S @ F[:, :, None])[:, :, 0])
    r_body = kinematics.body_moment_arms(geom.moment_arm, kinematics.angular_velocity_map(q))
    np.testing.assert_allclose(tau_T, np.einsum("nm,nmk->nk", F, r_body), rtol=1e-10, atol=1e-9)


def test_force_kernel_matches_muscle_state(trunk48):
    rng = np.random.default_rng(2)
    L = trunk48.muscles.optimal_length * rng.uniform(0.7, 1.4, (4, trunk48.n_muscles))
    Ld = rng.uniform(-0.3, 0.3, L.shape)
    a = rng.uniform(0, 1, L.shape)
    active, passive = _forces(Plant.from_model(trunk48), L, Ld, a)
    st = muscle_state(
        L,
        Ld,
        f_max=trunk48.f_max,
        optimal_length=trunk48.muscles.optimal_length,
        passive_slack_length=trunk48.muscles.passive_slack_length,
        params=trunk48.params,
    )
    np.testing.assert_allclose(active + passive, st.force(a), rtol=RTOL_KERNEL)


@pytest.mark.parametrize("engine", ENGINES)
def test_zero_gain_is_open_loop(trunk48, so_500, engine):
    pert = Perturbation.paper()
    open_loop = simulate(trunk48, so_500, perturbation=pert, engine=engine)
    zero = simulate(
        trunk48,
        so_500,
        perturbation=pert,
        engine=engine,
        reflex=reflex_gains(trunk48, gain=0.0, activation_per_rate=3.0, delay=0.04),
    )
    np.testing.assert_array_equal(zero.q, open_loop.q)
    assert np.all(zero.feedback_activation == 0.0)
    np.testing.assert_array_equal(zero.activation, np.clip(so_500.activation, 0, 1))


def test_drift_without_perturbation_is_small_and_loads_match_the_feedforward(trunk48, so_1k):
    res = simulate(trunk48, so_1k)
    m = res.measures_deg()
    assert m["end_position_error_deg"] < DRIFT_TOL_DEG
    assert m["end_velocity_error_deg_per_s"] < DRIFT_TOL_DEG
    # Along (nearly) the desired motion, forces and the L5-S1 load equal the feed-forward's.
    np.testing.assert_allclose(res.force, so_1k.force, atol=0.5)
    np.testing.assert_allclose(res.joint_load.compression, so_1k.joint_load.compression, atol=1.0)


def test_step_halving_changes_case2_end_errors_little(trunk48, so_500):
    kw = dict(reflex=reflex_gains(trunk48, gain=300.0), perturbation=Perturbation.paper())
    coarse = simulate(trunk48, so_500, **kw).measures_deg()
    fine = simulate(trunk48, so_500, options=IntegratorOptions(substeps=2), **kw).measures_deg()
    for key in (
        "end_position_error_deg",
        "end_velocity_error_deg_per_s",
        "mean_position_error_deg",
    ):
        assert abs(coarse[key] - fine[key]) < CONVERGENCE_TOL, key


def test_inverse_forward_round_trip_with_the_ideal_moment(trunk48):
    errors = []
    for rate in (250, 500):
        task = paper_task(rate)
        tau = dynamics.required_muscle_moment(trunk48.body, task.q, task.qd, task.qdd)
        q, qd = simulate_moment(trunk48, task, tau)
        errors.append(np.abs(q - task.q).max())
    assert errors[1] < 2e-4  # rad (0.01 deg), at 2 ms steps
    assert errors[0] / errors[1] > 3.0  # second order (linear moment between samples)


@pytest.mark.parametrize("engine", ENGINES)
def test_energy_is_conserved_with_passive_muscles_only(trunk48, engine):
    # a = 0 and no damping: passive force depends on length only, so kinetic + gravity +
    # passive elastic energy is conserved (3-D motion, gyroscopic terms included).
    n, rate = 401, 1000.0
    t = np.arange(n) / rate
    q0 = ss.from_clinical_deg([25.0, 6.0, -8.0])
    qd0 = np.array([-0.8, 0.4, 0.6])
    motion = ss.Motion(
        time=t, q=q0 + t[:, None] * qd0, qd=np.tile(qd0, (n, 1)), qdd=np.zeros((n, 3))
    )
    so = ss.static_optimization(trunk48, motion)
    so = dataclasses.replace(so, activation=np.zeros_like(so.activation))
    res = simulate(trunk48, so, engine=engine)
    mus, p = trunk48.muscles, trunk48.params

    def elastic(length, i):
        def force(x):
            return (
                trunk48.f_max[i]
                * passive_force((x - mus.passive_slack_length[i]) / mus.optimal_length[i], p)[0]
            )

        return (
            quad(force, mus.passive_slack_length[i], length, epsabs=1e-10)[0]
            if length > mus.passive_slack_length[i]
            else 0.0
        )

    samples = np.arange(0, n, 50)
    L = kinematics.muscle_geometry(
        mus.origin_S, mus.insertion_T, res.q[samples], second_derivatives=False
    ).length
    energy = dynamics.mechanical_energy(trunk48.body, res.q[samples], res.qd[samples])
    energy += np.array(
        [sum(elastic(L[k, i], i) for i in range(mus.n)) for k in range(samples.size)]
    )
    swing = np.ptp(dynamics.mechanical_energy(trunk48.body, res.q, res.qd))
    assert swing > 5.0  # energy really is exchanged
    assert np.ptp(energy) < 1e-6 * swing + 1e-6


@pytest.mark.parametrize("shape", ["rectangular", "half_sine"])
def test_step_averages_deliver_the_exact_impulse(shape):
    rng = np.random.default_rng(3)
    for _ in range(5):
        onset, duration, h = (
            rng.uniform(0.1, 0.2),
            rng.uniform(0.01, 0.1),
            rng.choice([1e-3, 3e-3, 7e-3]),
        )
        grid = np.arange(0, 0.4, h)
        avg = step_average(shape, onset, duration, grid[:-1], grid[1:])
        p = Perturbation(magnitude=30.0, onset=onset, duration=duration, shape=shape)
        assert np.sum(avg * h) * 30.0 == pytest.approx(p.impulse, rel=1e-12)
    assert Perturbation.paper().impulse == pytest.approx(2.1)
    assert shape_value("half_sine", 0.1, 0.1, np.array([0.15]))[0] == pytest.approx(1.0)


def test_perturbation_frames_and_validation(trunk48):
    p = Perturbation.paper()
    np.testing.assert_allclose(p.moment([0.1, 0.16, 0.23]), [[0, 0, 0], [0, 0, -30], [0, 0, 0]])
    with pytest.raises(ValueError, match="frame"):
        Perturbation(magnitude=1.0, frame="world")
    with pytest.raises(ValueError, match="shape"):
        Perturbation(magnitude=1.0, shape="triangle")
    with pytest.raises(ValueError, match="duration"):
        Perturbation(magnitude=1.0, duration=0.0)
    with pytest.raises(ValueError, match="direction"):
        Perturbation(magnitude=1.0, direction=[0, 0, 0])


@pytest.mark.parametrize("engine", ENGINES)
def test_pelvis_frame_pulse_turns_in_the_body_frame(trunk48, engine):
    # A lateral pulse fixed in the pelvis (+X_S) during flexion about Z: in T it has a
    # -sin(flexion)-weighted Y component, R^T e_x = (cos q0, -sin q0, 0).
    task = paper_task(200)
    so = ss.static_optimization(trunk48, task)
    pert = Perturbation(
        magnitude=10.0, direction=[1, 0, 0], frame="pelvis", onset=0.6, duration=0.2
    )
    res = simulate(trunk48, so, perturbation=pert, engine=engine)
    k = int(np.flatnonzero(res.time >= 0.7)[0])
    expected = 10.0 * kinematics.rotation(res.q[k])[0].T @ np.array([1.0, 0, 0])
    np.testing.assert_allclose(res.perturbation_moment_T[k], expected, atol=1e-9)
    assert abs(res.perturbation_moment_T[k, 1]) > 5.0


def test_bad_input_is_rejected(trunk48, so_500):
    st = stable_static_optimization(trunk48, paper_task(20))
    with pytest.raises(TypeError, match=r"\.stable or \.plain"):
        simulate(trunk48, st)
    with pytest.raises(ValueError, match="substeps"):
        IntegratorOptions(substeps=0)
    with pytest.raises(ValueError, match="interpolation"):
        IntegratorOptions(interpolation="cubic")
    with pytest.raises(TypeError, match="IntegratorOptions"):
        simulate(trunk48, so_500, options={"substeps": 2})
    with pytest.raises(ValueError, match="engine"):
        simulate(trunk48, so_500, engine="fortran")
    t = np.array([0.0, 0.1, 0.3, 0.4, 0.5])
    motion = ss.Motion(time=t, q=np.zeros((5, 3)), qd=np.zeros((5, 3)), qdd=np.zeros((5, 3)))
    with pytest.raises(ValueError, match="uniformly sampled"):
        simulate(trunk48, ss.static_optimization(trunk48, motion))


def test_error_measures_on_a_hand_made_overshoot():
    t = np.linspace(0, 1, 101)
    e = np.zeros((101, 3))
    e[:, 0] = np.sin(2 * np.pi * t) * np.exp(-t)  # swings +, then overshoots to -
    out = error_measures(t, e, np.zeros_like(e))
    assert out.overshoot == pytest.approx(-e[:, 0].min(), rel=1e-12)
    assert out.end_position_error == pytest.approx(abs(e[-1, 0]), abs=1e-15)
    assert out.mean_position_error == pytest.approx(np.abs(e[:, 0]).mean())


def test_error_measures_convert_to_degrees_by_field():
    # Positions in rad -> deg, velocities in rad/s -> deg/s, with the result files' names.
    m = ErrorMeasures(*(np.array([k + 1.0]) for k in range(6)))
    deg = m.in_degrees()
    assert list(deg) == [
        "end_position_error_deg",
        "end_velocity_error_deg_per_s",
        "mean_position_error_deg",
        "mean_velocity_error_deg_per_s",
        "peak_position_error_deg",
        "overshoot_deg",
    ]
    np.testing.assert_array_equal(list(deg.values()), np.degrees([[1.0], [2], [3], [4], [5], [6]]))
    assert list(m.as_dict()) == [name.rsplit("_deg", 1)[0] for name in deg]
    one = ErrorMeasures.concatenate([m, m])
    assert one.overshoot.shape == (2,)
    assert ErrorMeasures(*(np.float64(k) for k in range(6))).item().overshoot == 5.0


# ---- Case 3 vs Case 2 (paper Fig. 7): g = 300, the paper's 30 N·m flexion pulse. ---------


def test_stability_constraint_lowers_reflex_activation_and_errors(trunk48, so_1k):
    task = so_1k.motion
    st = stable_static_optimization(
        trunk48,
        task,
        constraint=StabilityConstraint(
            margin=1.0, stiffness=StiffnessModel.paper("bergmark", 10.0)
        ),
    )
    kw = dict(reflex=reflex_gains(trunk48, gain=300.0), perturbation=Perturbation.paper())
    case2 = simulate(trunk48, so_1k, **kw)
    case3 = simulate(trunk48, st.stable, **kw)
    il = trunk48.group_mask("IL")
    assert case3.feedback_activation[:, il].max() < 0.99 * case2.feedback_activation[:, il].max()
    assert case3.feedback_activation.sum() < 0.98 * case2.feedback_activation.sum()
    for key in ("end_position_error", "mean_position_error", "end_velocity_error"):
        assert getattr(case3, key) < 0.98 * getattr(case2, key), key


# ---- numba engine vs the numpy reference. ---------------------------------------------

_OUTPUTS = (
    "q",
    "qd",
    "qdd",
    "position_error",
    "velocity_error",
    "feedforward_activation",
    "spindle_rate",
    "feedback_activation",
    "activation",
    "active_force",
    "passive_force",
    "force",
    "perturbation_moment_T",
)


def assert_engines_agree(a, b):
    for name in _OUTPUTS:
        x, y = getattr(a, name), getattr(b, name)
        np.testing.assert_allclose(
            y, x, rtol=RTOL_ENGINE, atol=RTOL_ENGINE * np.abs(x).max(), err_msg=name
        )
    # Joint load: relative to the largest component (a shear of a sagittal motion is ~0).
    load = ("compression", "shear_anterior", "shear_right")
    scale = max(np.abs(getattr(a.joint_load, name)).max() for name in load)
    for name in load:
        x, y = getattr(a.joint_load, name), getattr(b.joint_load, name)
        np.testing.assert_allclose(y, x, rtol=RTOL_ENGINE, atol=RTOL_ENGINE * scale, err_msg=name)
    np.testing.assert_array_equal(a.time, b.time)
    assert a.step == b.step


def test_engines_agree_on_case2(trunk48, so_1k):
    kw = dict(reflex=reflex_gains(trunk48, gain=300.0), perturbation=Perturbation.paper())
    ref = simulate(trunk48, so_1k, engine="numpy", **kw)
    fast = simulate(trunk48, so_1k, engine="numba", **kw)
    assert ref.feedback_activation.max() > 0.1  # the reflex really acts
    assert_engines_agree(ref, fast)


def test_engines_agree_on_a_3d_motion_with_per_muscle_gains_and_delays(trunk48):
    # Delays off the step grid (interpolated taps), per-group and per-muscle values, the
    # continuous spindle law, a half-sine pulse fixed in the pelvis, two RK4 steps per
    # sample and zero-order hold of a_ff.
    task = ss.point_to_point(
        [0, 0, 0], ss.from_clinical_deg([30, 10, -15]), duration=0.4, rate_hz=250
    )
    so = ss.static_optimization(trunk48, task)
    reflex = reflex_gains(
        trunk48,
        gain=400.0,
        delay=0.0213,
        continuous=True,
        groups={"RA": {"gain": 150.0, "delay": 0.0305}},
        muscles={trunk48.muscles.names[0]: {"delay": 0.0351, "gain": 800.0}},
    )
    pert = Perturbation(
        magnitude=25.0,
        direction=[0.3, -0.2, -1.0],
        frame="pelvis",
        onset=0.1,
        duration=0.05,
        shape="half_sine",
    )
    kw = dict(
        reflex=reflex,
        perturbation=pert,
        options=IntegratorOptions(substeps=2, interpolation="zoh"),
    )
    ref = simulate(trunk48, so, engine="numpy", **kw)
    fast = simulate(trunk48, so, engine="numba", **kw)
    assert np.ptp(ref.q, axis=0).min() > 0.05  # a 3-D motion
    assert ref.feedback_activation.max() > 0.01
    assert_engines_agree(ref, fast)


def test_missing_numba_falls_back_to_numpy_with_a_warning(trunk48, monkeypatch):
    module = importlib.import_module("spinestab.forward.engine")
    so = ss.static_optimization(trunk48, paper_task(100))
    ref = simulate(trunk48, so, engine="numpy")
    monkeypatch.setattr(module, "_forward_kernels", None)
    with pytest.warns(RuntimeWarning, match="numba is not installed"):
        res = simulate(trunk48, so)
    np.testing.assert_array_equal(res.q, ref.q)


def _imported_modules(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            names.add(node.module or "")
    return names


def test_forward_kernels_import_only_numpy_numba_and_modules_without_numba():
    # The kernels module may import numpy, numba, a few standard modules and spinestab
    # modules that do not import numba themselves (so that numba stays confined there).
    src = Path(__file__).resolve().parents[1] / "src"
    names = _imported_modules(src / "spinestab" / "forward" / "kernels.py")
    assert {n.split(".")[0] for n in names} <= {
        "__future__",
        "inspect",
        "textwrap",
        "typing",
        "numpy",
        "numba",
        "spinestab",
    }, names
    for name in (n for n in names if n.startswith("spinestab")):
        module = src / Path(*name.split("."))
        path = module / "__init__.py" if module.is_dir() else module.with_suffix(".py")
        assert not any(n.split(".")[0] == "numba" for n in _imported_modules(path)), name


@pytest.mark.parametrize(
    "module, name",
    [("spinestab.forward.kernels", "_exp"), ("spinestab.forward.chain_kernels", "_exp_row")],
)
def test_kernel_exp_agrees_with_numpy(module, name):
    # The kernels' vectorised exp of the muscle curves (the single joint's f_L, f_P; the
    # chain's, the same range reduction with the polynomial in pairs): within ~1 ulp.
    exp = getattr(pytest.importorskip(module), name)
    rng = np.random.default_rng(7)
    x = np.concatenate(
        [
            rng.uniform(-700.0, 700.0, 4000),
            rng.uniform(-50.0, 50.0, 4000),
            rng.uniform(-1.0, 1.0, 4000),
            [0.0, -0.0, 1e-300, -700.0, 700.0, np.log(2.0) / 2, -np.log(2.0) / 2],
        ]
    )
    got = x.copy()
    exp(got, np.empty(x.size, np.int64))
    np.testing.assert_allclose(got, np.exp(x), rtol=3e-16, atol=0.0)
    nan = np.array([np.nan, 1.0])
    exp(nan, np.empty(2, np.int64))
    assert np.isnan(nan[0]) and nan[1] == pytest.approx(np.e, rel=3e-16)


def test_chain_kernel_sincos_agrees_with_numpy():
    # The chain kernel's sin and cos of the joint angles (reduction by pi/2, fdlibm's
    # kernels): within 1 ulp of numpy's; beyond 1e5 rad, infinities and NaN by libm.
    ck = pytest.importorskip("spinestab.forward.chain_kernels")
    rng = np.random.default_rng(11)
    x = np.concatenate(
        [
            rng.uniform(-1.6, 1.6, 20000),
            rng.uniform(-50.0, 50.0, 20000),
            rng.uniform(-1e5, 1e5, 5000),
            [0.0, 1e-300, np.pi / 4, np.pi / 2, np.pi, 1.5 * np.pi, 2.0 * np.pi, 3e5, -1e9],
        ]
    )
    c, s = np.empty_like(x), np.empty_like(x)
    ck._sincos(x, c, s)
    for got, want in ((c, np.cos(x)), (s, np.sin(x))):
        # 1 ulp; near a zero of sin or cos an absolute 1e-20 (the reduction's dropped tail,
        # 7e-27 at pi: relative to a value of 1e-16 that is many ulp of it).
        tol = np.maximum(np.spacing(np.abs(want)), 1e-20)
        assert np.all(np.abs(got - want) <= tol)
    special = np.array([np.inf, -np.inf, np.nan])
    c, s = np.empty(3), np.empty(3)
    ck._sincos(special, c, s)
    assert np.isnan(c).all() and np.isnan(s).all()


def test_kernel_spindle_power_agrees_with_numpy():
    # The kernel's Ldot^0.3 (spindle law; a few ulp) against numpy's.
    fk = pytest.importorskip("spinestab.forward.kernels")
    rng = np.random.default_rng(7)
    v = np.concatenate([10.0 ** rng.uniform(-12.0, 1.0, 4000), [1.0, 2.0, np.sqrt(2.0), 1e-300]])
    out = np.empty_like(v)
    fk._pow(v, 0.3, out, np.empty(v.size, np.int64), np.empty(v.size, np.int64))
    np.testing.assert_allclose(out, v**0.3, rtol=2e-15, atol=0.0)


@pytest.mark.slow
def test_a_model_larger_than_the_shared_layout_runs_compiled(trunk48):
    # 12 copies of the 48 lines (576 muscles, each with a twelfth of the PCSA): more than
    # the shared row stride, so the kernel of the next stride is compiled; same numbers as
    # the numpy reference, and the moments of the original model.
    fk = pytest.importorskip("spinestab.forward.kernels")
    m = trunk48.muscles
    copies = 12
    big = ss.build_model(
        ss.ModelSpec(
            ss.MuscleSet(
                names=tuple(f"{n}_{k}" for k in range(copies) for n in m.names),
                groups=m.groups * copies,
                sides=m.sides * copies,
                origin_S=np.tile(m.origin_S, (copies, 1)),
                insertion_T=np.tile(m.insertion_T, (copies, 1)),
                pcsa=np.tile(m.pcsa / copies, copies),
                optimal_length=np.tile(m.optimal_length, copies),
                passive_slack_length=np.tile(m.passive_slack_length, copies),
            ),
            body=trunk48.body,
            params=trunk48.params,
        )
    )
    assert big.n_muscles > fk.MIN_ROW_STRIDE
    so = ss.static_optimization(big, paper_task(100))
    kw = dict(reflex=reflex_gains(big, gain=300.0), perturbation=Perturbation.paper())
    fast = simulate(big, so, engine="numba", **kw)
    assert fk.kernels_for(big.n_muscles).serial.signatures  # its own compiled kernel
    assert_engines_agree(simulate(big, so, engine="numpy", **kw), fast)
    small = simulate(
        trunk48,
        ss.static_optimization(trunk48, paper_task(100)),
        engine="numba",
        reflex=reflex_gains(trunk48, gain=300.0),
        perturbation=Perturbation.paper(),
    )
    np.testing.assert_allclose(fast.q, small.q, rtol=0, atol=1e-9)


def test_each_kernel_has_one_signature_after_simulations_and_sweeps(trunk48, compiled_kernels):
    # The session fixture compiled both kernels; a single run, sweeps on 1 and 2 threads
    # with and without progress blocks and muscle records reuse that one signature.
    pytest.importorskip("spinestab.forward.kernels")
    so = ss.static_optimization(trunk48, paper_task(100))
    kw = dict(reflex=reflex_gains(trunk48, gain=300.0), perturbation=Perturbation.paper())
    simulate(trunk48, so, engine="numba", **kw)
    simulate(trunk48, so, engine="numba", options=IntegratorOptions(2, "zoh"))
    spec = SweepSpec(gain=[0.0, 300.0], delay=[0.02, 0.0213], grid=True)
    for threads in (1, 2):
        sweep(trunk48, so, spec, engine="numba", threads=threads, progress=lambda d, t: None)
    after = kernel_signatures()
    assert after == compiled_kernels
    assert [len(s) for s in after.values()] == [1, 1]


@pytest.mark.parametrize("engine", ["numba", "numpy"])
def test_open_loop_at_steps_longer_than_the_paper_delay(trunk48, engine):
    # g = 0 has no delay to honour: a 50 ms step (20 Hz) must not trip the delay check,
    # and the run is the same whatever the (irrelevant) delay of the zero-gain reflex.
    task = ss.point_to_point([0, 0, 0], ss.from_clinical_deg([20, 0, 0]), duration=1.0, rate_hz=20)
    so = ss.static_optimization(trunk48, task)
    pulse = Perturbation(magnitude=10.0, onset=0.3, duration=0.2)
    open_loop = simulate(trunk48, so, perturbation=pulse, engine=engine)
    zero_gain = simulate(
        trunk48,
        so,
        perturbation=pulse,
        engine=engine,
        reflex=reflex_gains(trunk48, gain=0.0, delay=0.2),
    )
    assert np.all(np.isfinite(open_loop.q)) and np.all(open_loop.feedback_activation == 0.0)
    np.testing.assert_array_equal(open_loop.q, zero_gain.q)


@pytest.mark.slow
def test_a_second_process_loads_the_kernels_from_the_disk_cache():
    # Compiling takes seconds; a new process must find both kernels in numba's cache (a
    # change that made the cache key differ per process would compile on every run).
    pytest.importorskip("spinestab.forward.kernels")
    probe = (
        "import spinestab as ss\n"
        "from spinestab.forward import kernels as k\n"
        "from spinestab.forward.engine import compile_kernels\n"
        "compile_kernels(ss.load_model(), parallel=True)\n"
        "print(sum(k.integrate_serial.stats.cache_hits.values()),"
        " sum(k.integrate_parallel.stats.cache_hits.values()))\n"
    )
    import subprocess
    import sys

    runs = [
        subprocess.run(
            [sys.executable, "-c", probe], capture_output=True, text=True, timeout=600, check=True
        )
        for _ in range(2)
    ]
    assert runs[1].stdout.split() == ["1", "1"], [r.stdout for r in runs]


def test_a_background_compile_is_waited_for_once(trunk48, monkeypatch):
    pytest.importorskip("spinestab.forward.kernels")
    from spinestab.forward import engine

    assert not engine.compile_kernels_in_background(trunk48)  # compiled for the session
    monkeypatch.setattr(engine, "_COMPILED", set())  # as in a new process
    assert engine.compile_kernels_in_background(trunk48)
    child = next(iter(engine._BACKGROUND.values()))
    assert not engine.compile_kernels_in_background(trunk48)  # one child per kernel
    engine.compile_kernels(trunk48)
    assert engine._BACKGROUND == {} and child.exitcode == 0
    assert not engine.compiling_in_background()


def test_a_background_compile_is_reported_while_its_child_runs(trunk48, monkeypatch):
    # The child loads the session's kernels from the cache and then exits: reported as at
    # work until it has ended, and not once compile_kernels has waited for it.
    pytest.importorskip("spinestab.forward.kernels")
    from spinestab.forward import engine

    assert not engine.compiling_in_background()
    monkeypatch.setattr(engine, "_COMPILED", set())  # as in a new process
    assert engine.compile_kernels_in_background(trunk48)
    child = next(iter(engine._BACKGROUND.values()))
    child.join()
    assert not engine.compiling_in_background()  # ended: nothing to make room for
    engine.compile_kernels(trunk48)
    assert not engine.compiling_in_background() and engine._BACKGROUND == {}
    assert gc.isenabled()  # off only while compiling


def test_compiling_leaves_the_garbage_collector_as_it_was(trunk48, monkeypatch):
    pytest.importorskip("spinestab.forward.kernels")
    from spinestab.forward import engine

    monkeypatch.setattr(engine, "_COMPILED", set())
    gc.disable()
    try:
        engine.compile_kernels(trunk48)
        assert not gc.isenabled()
    finally:
        gc.enable()
    engine.compile_kernels(trunk48)
    assert gc.isenabled()


@pytest.mark.slow
def test_after_a_background_compile_this_process_loads_the_kernels(tmp_path):
    # With an empty cache the child compiles and writes it; this process must then load
    # the kernel from the cache rather than compile it a second time.
    pytest.importorskip("spinestab.forward.kernels")
    probe = (
        "import spinestab as ss\n"
        "from spinestab.forward import kernels as k\n"
        "from spinestab.forward.engine import compile_kernels, compile_kernels_in_background\n"
        "model = ss.load_model()\n"
        "assert compile_kernels_in_background(model)\n"
        "compile_kernels(model)\n"
        "print(sum(k.integrate_serial.stats.cache_hits.values()))\n"
    )
    import os
    import subprocess
    import sys

    env = dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path))
    done = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, timeout=900, env=env
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["1"], done.stdout


def test_turning_a_pulse_about_the_long_axis_walks_flexion_to_right_bend_and_extension():
    """The study's perturbation_direction_deg: a flexion moment turned by +90 deg is a right
    lateral-bending moment, by 180 deg an extension moment; the axial part and the length
    are kept (clinical moment directions from conventions, not from the function)."""
    from spinestab.conventions import moment_from_clinical
    from spinestab.forward.perturbation import turned_about_long_axis

    flexion = moment_from_clinical([0.0, 0.0, 1.0])
    right_bend = moment_from_clinical([1.0, 0.0, 0.0])
    out = turned_about_long_axis(flexion, np.deg2rad([0.0, 90.0, 180.0, -90.0]))
    np.testing.assert_allclose(out[0], flexion, atol=1e-15)
    np.testing.assert_allclose(out[1], right_bend, atol=1e-15)
    np.testing.assert_allclose(out[2], -flexion, atol=1e-15)
    np.testing.assert_allclose(out[3], -right_bend, atol=1e-15)
    mixed = np.array([0.6, 0.48, -0.64])
    turned = turned_about_long_axis(mixed, np.deg2rad([37.0]))[0]
    assert turned[1] == mixed[1]
    np.testing.assert_allclose(np.linalg.norm(turned), np.linalg.norm(mixed), rtol=1e-15)


# ---- running peaks of the L5-S1 load. -------------------------------------------------


@pytest.fixture(scope="module")
def loaded_3d(trunk48):
    # A 3-D motion with a held box, a ground-fixed mass, a time-varying ground-direction
    # pull and a follower force: every part of the loads' force on the trunk.
    from spinestab.mechanics.loads import HeldMass, Loads, PointForce

    task = ss.point_to_point(
        [0, 0, 0], ss.from_clinical_deg([40, 10, -10]), duration=0.6, rate_hz=500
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
    strong = trunk48.replace(params={"specific_tension": 1.0e6})
    so = ss.static_optimization(strong, task, loads=loads)
    assert so.feasible and so.frames.loads is not None
    return so


def _peak_run(so, engine, *, record, substeps=1):
    from spinestab.forward.engine import integrate, schedule
    from spinestab.forward.simulate import _single_batch

    model = so.model
    reflex = reflex_gains(model, gain=300.0, delay=0.0213)
    pert = Perturbation(magnitude=40.0, direction=[0.3, 0.0, -1.0], onset=0.1, duration=0.05)
    sched = schedule(model, so, IntegratorOptions(substeps=substeps))
    batch = _single_batch(model, reflex, pert)
    traj = integrate(Plant.from_model(model), sched, batch, engine=engine, record_muscles=record)
    kw = dict(reflex=reflex, perturbation=pert, options=IntegratorOptions(substeps=substeps))
    return traj, simulate(model, so, engine=engine, **kw)


@pytest.mark.parametrize("engine", ENGINES)
def test_running_load_peaks_equal_the_maxima_of_the_recorded_joint_load(loaded_3d, engine):
    # One step per sample: the step points are the samples, so the running peaks (kept
    # without the muscle records) are the maxima of the joint load simulate() reports.
    bare, res = _peak_run(loaded_3d, engine, record=False)
    full, _ = _peak_run(loaded_3d, engine, record=True)
    load = res.joint_load
    shear = dynamics.total_shear(load)
    assert np.abs(load.shear_right).max() > 10.0  # a lateral shear as well
    assert bare.peak_compression.shape == bare.peak_shear.shape == (1,)
    np.testing.assert_allclose(bare.peak_compression[0], load.compression.max(), rtol=1e-13)
    np.testing.assert_allclose(bare.peak_shear[0], shear.max(), rtol=1e-13)
    # The loads' force counts: without it the peak compression differs by newtons.
    ext = loaded_3d.frames.loads.force_at(res.q)
    assert abs((load.compression + ext[:, 1]).max() - bare.peak_compression[0]) > 1.0
    # Recording the muscles changes nothing.
    np.testing.assert_array_equal(full.peak_compression, bare.peak_compression)
    np.testing.assert_array_equal(full.peak_shear, bare.peak_shear)


def test_engines_agree_on_the_running_load_peaks_between_samples(loaded_3d):
    # Two steps per sample: the peaks also see the step points between samples.
    ref, ref_sim = _peak_run(loaded_3d, "numpy", record=False, substeps=2)
    fast, _ = _peak_run(loaded_3d, "numba", record=False, substeps=2)
    for name in ("peak_compression", "peak_shear"):
        a, b = getattr(ref, name), getattr(fast, name)
        np.testing.assert_allclose(b, a, rtol=RTOL_ENGINE, err_msg=name)
    load = ref_sim.joint_load
    tol = 1e-12 * load.compression.max()
    assert ref.peak_compression[0] >= load.compression.max() - tol
    assert ref.peak_shear[0] >= dynamics.total_shear(load).max() - tol
