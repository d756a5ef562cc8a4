"""Forward dynamics of the lumbar chain: the equations of motion against the inverse dynamics
and the mass matrix, the inverse-forward round trip and its convergence, energy
conservation, the single-joint limit against the single-joint forward simulation, the
delayed reflexes, and bad input."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from spinestab.conventions import from_clinical_deg
from spinestab.errors import InputError
from spinestab.forward.chain_simulate import chain_acceleration, simulate_chain
from spinestab.forward.engine import IntegratorOptions
from spinestab.forward.perturbation import Perturbation
from spinestab.forward.reflex import reflex_gains
from spinestab.forward.simulate import simulate
from spinestab.io import christophy
from spinestab.io.muscle_table import load_model
from spinestab.mechanics import chain_dynamics as cd
from spinestab.mechanics.chain import (
    N_CHAIN_DOF,
    chain_from_single_joint,
    mode_matrix,
    straight_line_chain,
)
from spinestab.mechanics.chain_kinematics import chain_geometry, chain_pose
from spinestab.mechanics.chain_stability import mass_matrix
from spinestab.mechanics.motion import point_to_point
from spinestab.optimize.chain_static import chain_static_optimization
from spinestab.optimize.static import static_optimization

#: The round trip: the error of linear feed-forward interpolation between samples is
#: O(dt^2); measured ratios of the peak error per halving of dt, 3.9-4.0 (rhythm and
#: independent levels).
ORDER_MIN = 1.8


@pytest.fixture(scope="module")
def chain():
    return christophy.load_christophy_chain().model


def rhythm_motion(chain, target_deg, duration, rate_hz):
    """A 3-D trunk motion spread over the levels by the rhythm: (time, q, qd, qdd)."""
    motion = point_to_point(
        np.zeros(3), from_clinical_deg(target_deg), duration=duration, rate_hz=rate_hz
    )
    C = mode_matrix(chain, "rhythm")
    return (motion.time, *(x @ C.T for x in (motion.q, motion.qd, motion.qdd)))


# --- the equations of motion -------------------------------------------------------------


def test_forward_acceleration_inverts_the_inverse_dynamics(chain):
    rng = np.random.default_rng(3)
    q = rng.normal(0.0, 0.08, N_CHAIN_DOF)
    qd = rng.normal(0.0, 0.5, N_CHAIN_DOF)
    force = rng.uniform(0.0, 200.0, chain.n_muscles)
    ext = np.array([3.0, -2.0, 5.0])
    qdd = chain_acceleration(chain, q, qd, force, external_moment_S=ext)
    dyn = cd.level_dynamics(chain, q, qd, qdd, external_moment_S=ext)
    # Required muscle moment = the fascicles' moment, every level and axis.
    muscle = np.einsum("m,mjk->jk", force, chain_geometry(chain, q[None]).level_moment_arm[0])
    np.testing.assert_allclose(dyn.required_muscle[0], muscle, atol=1e-9 * np.abs(muscle).max())


def test_reduced_acceleration_solves_the_projected_equations(chain):
    rng = np.random.default_rng(4)
    C = mode_matrix(chain, "rhythm")
    q, qd = C @ rng.normal(0.0, 0.3, 3), C @ rng.normal(0.0, 1.0, 3)
    force = rng.uniform(0.0, 200.0, chain.n_muscles)
    qdd = chain_acceleration(chain, q, qd, force, mode="rhythm")
    assert np.abs(qdd - C @ np.linalg.pinv(C) @ qdd).max() < 1e-12  # in the mode's range
    # C^T (M qdd + h - Q_g - Q_pas - Q_mus) = 0 with M from the kinetic energy.
    M = mass_matrix(chain, q)[0]
    tau0 = cd.generalised_moment(
        chain_pose(chain, q[None]), cd.level_dynamics(chain, q, qd).required_muscle
    )[0]
    Q_mus = -chain_geometry(chain, q[None]).moment_arm[0].T @ force
    np.testing.assert_allclose(C.T @ (M @ qdd + tau0), C.T @ Q_mus, atol=1e-9 * np.abs(Q_mus).max())


# --- (1) inverse -> forward round trip ---------------------------------------------------


@pytest.mark.parametrize(
    "mode, target_deg", [("rhythm", [30.0, 10.0, 5.0]), ("independent", [5.0, 1.0, 0.5])]
)
def test_round_trip_converges_with_the_sampling_interval(chain, mode, target_deg):
    peaks = []
    for rate in (100.0, 200.0, 400.0):
        time, q, qd, qdd = rhythm_motion(chain, target_deg, 0.2, rate)
        ff = chain_static_optimization(chain, q, qd, qdd, mode=mode)
        assert ff.feasible
        res = simulate_chain(chain, ff, time, q, qd)
        peaks.append(np.abs(res.position_error).max())
        assert np.abs(res.feedback_activation).max() == 0.0  # open loop
    ratios = np.array(peaks[:-1]) / np.array(peaks[1:])
    assert np.all(ratios > 2.0**ORDER_MIN), (peaks, ratios)
    assert peaks[-1] < np.radians(0.01)


def test_loads_and_forces_along_the_round_trip_match_the_feedforward(chain):
    time, q, qd, qdd = rhythm_motion(chain, [30.0, 10.0, 5.0], 0.2, 400.0)
    ff = chain_static_optimization(chain, q, qd, qdd, mode="rhythm")
    res = simulate_chain(chain, ff, time, q, qd)
    np.testing.assert_array_equal(res.activation, ff.activation)  # no feedback, a in [0, 1]
    # The actual motion is within 5e-5 rad of the desired one: forces and loads follow.
    np.testing.assert_allclose(res.force, ff.force, atol=2e-3 * ff.force.max())
    np.testing.assert_allclose(
        res.loads.compression, ff.loads.compression, atol=2e-3 * ff.loads.compression.max()
    )
    assert res.mode == "rhythm" and res.time.shape == (time.size,)
    with pytest.raises(ValueError):
        res.q[0, 0] = 1.0  # read-only


# --- (2) energy --------------------------------------------------------------------------


def test_passive_chain_conserves_energy_to_rk4_accuracy(chain):
    passive = chain.replace(f_max=np.zeros(chain.n_muscles))
    rng = np.random.default_rng(5)
    q0 = rng.normal(0.0, 0.03, N_CHAIN_DOF)
    qd0 = rng.normal(0.0, 0.3, N_CHAIN_DOF)
    time = np.linspace(0.0, 0.05, 51)
    q = q0 + time[:, None] * qd0  # only the start matters (no muscles, no reflexes)
    qd = np.broadcast_to(qd0, q.shape)
    a = np.zeros((time.size, chain.n_muscles))
    drift = []
    for substeps in (2, 4):
        res = simulate_chain(passive, a, time, q, qd, options=IntegratorOptions(substeps=substeps))
        E = (
            cd.kinetic_energy(passive, res.q, res.qd)
            + cd.gravity_potential(passive, res.q)
            + 0.5 * np.einsum("nk,k->n", res.q**2, passive.passive_stiffness.reshape(-1))
        )
        T0 = cd.kinetic_energy(passive, q0, qd0)[0]
        drift.append(np.abs(E - E[0]).max() / T0)
    # RK4: energy error O(h^4), a factor ~16 per halving of the step (measured: DRIFT).
    assert drift[1] < 1e-6 and drift[0] / drift[1] > 12.0, drift


# --- (3) the single-joint limit ----------------------------------------------------------


@pytest.mark.parametrize("engine", ["numpy", "numba"])
def test_single_joint_limit_reproduces_the_single_joint_case2(engine):
    if engine == "numba":
        pytest.importorskip("numba")
    model = load_model()
    limit = chain_from_single_joint(model, christophy.load_christophy_chain().model)
    motion = point_to_point(
        np.zeros(3), from_clinical_deg([60.0, 0.0, 0.0]), duration=1.0, rate_hz=500.0
    )
    single_ff = static_optimization(model, motion)
    kw = dict(perturbation=Perturbation.paper())
    single = simulate(
        model, single_ff, reflex=reflex_gains(model, gain=300.0), engine="numpy", **kw
    )

    def pad(x):
        out = np.zeros((x.shape[0], N_CHAIN_DOF))
        out[:, :3] = x
        return out

    q, qd, qdd = pad(motion.q), pad(motion.qd), pad(motion.qdd)
    ff = chain_static_optimization(limit, q, qd, qdd, mode="l5s1")
    res = simulate_chain(
        limit, ff, motion.time, q, qd, reflex=reflex_gains(limit, gain=300.0), **kw
    )
    assert np.abs(res.q[:, 3:]).max() == 0.0
    # Case 2 deviates by degrees; the two formulations agree to round-off (measured: q 4e-16
    # rad, qd 2e-15 rad/s, feedback 6e-15, forces 4e-12 N, compression 1e-11 N).
    assert np.abs(single.position_error).max() > np.radians(1.0)
    np.testing.assert_allclose(res.q[:, :3], single.q, atol=1e-12)
    np.testing.assert_allclose(res.qd[:, :3], single.qd, atol=1e-11)
    np.testing.assert_allclose(res.feedback_activation, single.feedback_activation, atol=1e-11)
    np.testing.assert_allclose(res.force, single.force, atol=1e-8)
    np.testing.assert_allclose(
        res.loads.compression[:, 0], single.joint_load.compression, atol=1e-8
    )
    # The body-frame pulse: T components of the single joint = top-body components here.
    R_top = chain_pose(limit, res.q).R[:, -1]
    np.testing.assert_allclose(
        np.einsum("nba,nb->na", R_top, res.perturbation_moment_S),
        single.perturbation_moment_T,
        atol=1e-12,
    )


# --- (4) reflexes ------------------------------------------------------------------------


@pytest.fixture(scope="module")
def upright(chain):
    """Standing upright for 0.35 s, rhythm, min sum a^2 feed-forward."""
    time = np.arange(351) * 1e-3
    q = np.zeros((time.size, N_CHAIN_DOF))
    ff = chain_static_optimization(chain, q, mode="rhythm")
    return time, q, ff


def test_higher_gain_reduces_the_peak_deviation(chain, upright):
    time, q, ff = upright
    pert = Perturbation(magnitude=15.0, onset=0.05, duration=0.05)
    peak = []
    for g in (0.0, 300.0, 1000.0):
        res = simulate_chain(
            chain, ff, time, q, q, reflex=reflex_gains(chain, gain=g), perturbation=pert
        )
        peak.append(res.mode_measures().peak_position_error)
    assert peak[0] > peak[1] > peak[2], peak
    assert peak[0] > np.radians(1.0)


def test_feedback_starts_one_delay_after_the_onset(chain, upright):
    time, q, ff = upright
    pert = Perturbation(magnitude=15.0, onset=0.05, duration=0.05)
    delay = 0.025
    reflex = reflex_gains(chain, gain=300.0, delay=delay)
    quiet = simulate_chain(chain, ff, time, q, q, reflex=reflex)
    hit = simulate_chain(chain, ff, time, q, q, reflex=reflex, perturbation=pert)
    before = time <= pert.onset + delay + 1e-12
    np.testing.assert_array_equal(
        hit.feedback_activation[before], quiet.feedback_activation[before]
    )
    assert np.abs(hit.q[time <= pert.onset] - quiet.q[time <= pert.onset]).max() == 0.0
    # The pulse stretches fascicles from the onset on, their feedback arrives tau later.
    diff = np.abs(hit.feedback_activation - quiet.feedback_activation).max(axis=1)
    first = time[np.flatnonzero(diff > 0.0)[0]]
    assert first == pytest.approx(pert.onset + delay + 1e-3)
    assert hit.feedback_activation.min() >= 0.0 and hit.activation.max() <= 1.0


def test_pelvis_frame_pulse_is_fixed_in_space(chain, upright):
    time, q, ff = upright
    pert = Perturbation(magnitude=15.0, onset=0.05, duration=0.05, frame="pelvis")
    res = simulate_chain(chain, ff, time, q, q, perturbation=pert)
    on = np.abs(res.perturbation_moment_S).max(axis=1) > 0.0
    np.testing.assert_allclose(res.perturbation_moment_S[on], [[0.0, 0.0, -15.0]] * on.sum())


# --- (5) bad input -----------------------------------------------------------------------


def test_bad_input_is_rejected(chain, upright):
    time, q, ff = upright
    bad = [
        dict(q=q[:, :3]),
        dict(qd=q[:-1]),
        dict(time=time[:, None]),
        dict(time=np.r_[time[:-1], time[-1] + 0.01]),
        dict(q=q + mode_matrix(chain, "l5s1") @ [0.0, 0.0, 0.1]),  # not a rhythm posture
        dict(reflex=reflex_gains(chain, gain=300.0, delay=0.0005)),  # shorter than a step
        dict(reflex=reflex_gains(load_model(), gain=300.0)),  # another model's muscles
        dict(perturbation="pulse"),
        dict(options={"substeps": 2}),
        dict(mode="independent"),  # not the feedforward's
        dict(feedforward=np.zeros((time.size, 3))),
        dict(feedforward=np.full((time.size, chain.n_muscles), 1.5)),
        dict(model=load_model()),
        dict(engine="fortran"),
    ]
    base = dict(model=chain, feedforward=ff, time=time, q=q, qd=q)
    for change in bad:
        kw = {**base, **change}
        args = [kw.pop(k) for k in ("model", "feedforward", "time", "q", "qd")]
        with pytest.raises(InputError):
            simulate_chain(*args, **kw)
    with pytest.raises(InputError, match="delay"):
        reflex_gains(chain, gain=300.0, delay=-0.01)
    with pytest.raises(KeyError, match="no muscle group"):
        reflex_gains(chain, groups={"nope": {"gain": 1.0}})


# --- the compiled kernel -----------------------------------------------------------------

#: numba kernel vs numpy reference, relative to the largest value of each output: the same
#: equations by Jacobians instead of the recursion, in another order; measured <= 1.4e-12
#: (independent/body 1.2e-12 in qdd, rhythm/pelvis 2.0e-13, l5s1/body 1.4e-12).
RTOL_ENGINE = 1e-10


@pytest.mark.parametrize(
    "mode, frame", [("independent", "body"), ("rhythm", "pelvis"), ("l5s1", "body")]
)
def test_kernel_agrees_with_the_numpy_reference(chain, mode, frame):
    pytest.importorskip("numba")
    time, q, qd, qdd = rhythm_motion(chain, [5.0, 1.0, 0.5], 0.05, 1000.0)
    if mode == "l5s1":
        q, qd, qdd = (np.where(np.arange(N_CHAIN_DOF) < 3, x, 0.0) for x in (q, qd, qdd))
    ff = chain_static_optimization(chain, q, qd, qdd, mode=mode)
    group = chain.groups[0]
    # A delay between step points (interpolated taps) and per-group gains; with independent
    # levels one group's delay differs (the kernel's loop for per-fascicle taps; the others
    # take its loop for one tap shared by every fascicle).
    override = {"gain": 900.0} | ({"delay": 0.018} if mode == "independent" else {})
    kw = dict(
        reflex=reflex_gains(chain, gain=300.0, delay=0.0125, groups={group: override}),
        perturbation=Perturbation(
            magnitude=20.0, onset=0.01, duration=0.02, frame=frame, shape="half_sine"
        ),
        options=IntegratorOptions(substeps=2),
    )
    ref = simulate_chain(chain, ff, time, q, qd, engine="numpy", **kw)
    fast = simulate_chain(chain, ff, time, q, qd, engine="numba", **kw)
    assert np.abs(ref.feedback_activation).max() > 0.0
    for name in (
        "q",
        "qd",
        "qdd",
        "spindle_rate",
        "feedback_activation",
        "activation",
        "force",
        "perturbation_moment_S",
    ):
        a, b = getattr(ref, name), getattr(fast, name)
        np.testing.assert_allclose(b, a, rtol=0, atol=RTOL_ENGINE * np.abs(a).max(), err_msg=name)
    for name in ("compression", "shear_anterior", "shear_right"):  # the kernel's reactions
        a, b = getattr(ref.loads, name), getattr(fast.loads, name)
        scale = np.abs(ref.loads.compression).max()
        np.testing.assert_allclose(b, a, rtol=0, atol=RTOL_ENGINE * scale, err_msg=name)


def test_kernel_agrees_with_the_numpy_reference_on_other_runs_of_segments(chain):
    """The kernel's segment loop runs whole vectors of 8 on into the next run's segments
    (recomputed by that run) and the table's padding, its muscle loops over the rows'
    padding: with straight lines instead of the via points the runs of segments joining
    the same two bodies have other lengths, and the last one ends where no vector does."""
    pytest.importorskip("numba")
    from spinestab.forward import chain_simulate

    straight, _ = straight_line_chain(chain)
    groups = chain_simulate._kernel_tables(straight)[0][2]
    sizes = groups[:, 1] - groups[:, 0]
    assert np.any(sizes % 8 != 0) and groups[-1, 1] % 8 != 0 and straight.n_muscles % 8 != 0
    time, q, qd, qdd = rhythm_motion(straight, [5.0, 1.0, 0.5], 0.03, 1000.0)
    ff = chain_static_optimization(straight, q, qd, qdd, mode="independent")
    kw = dict(
        reflex=reflex_gains(straight, gain=300.0),
        perturbation=Perturbation(magnitude=20.0, onset=0.005, duration=0.01),
    )
    ref = simulate_chain(straight, ff, time, q, qd, engine="numpy", **kw)
    fast = simulate_chain(straight, ff, time, q, qd, engine="numba", **kw)
    for name in ("q", "qdd", "spindle_rate", "activation", "force"):
        a, b = getattr(ref, name), getattr(fast, name)
        np.testing.assert_allclose(b, a, rtol=0, atol=RTOL_ENGINE * np.abs(a).max(), err_msg=name)
    a, b = ref.loads.compression, fast.loads.compression
    np.testing.assert_allclose(b, a, rtol=0, atol=RTOL_ENGINE * np.abs(a).max())


def test_kernel_tables_are_built_once_per_model(chain):
    pytest.importorskip("numba")
    from spinestab.forward import chain_simulate

    tables = chain_simulate._kernel_tables(chain)
    assert chain_simulate._kernel_tables(chain) is tables
    other = chain.replace(f_max=2.0 * chain.f_max)
    other_tables = chain_simulate._kernel_tables(other)
    assert other_tables is not tables
    np.testing.assert_array_equal(other_tables[2][0], 2.0 * tables[2][0])  # f_max
    # The same-body segments' constant lengths and the spanning segments make the paths.
    geometry = tables[0]
    lengths = chain_simulate._chain_kernels.path_lengths(np.zeros((1, N_CHAIN_DOF)), *geometry)
    np.testing.assert_allclose(
        lengths[0], chain_geometry(chain, np.zeros((1, N_CHAIN_DOF))).length[0], rtol=1e-14
    )


def test_a_background_compile_of_the_chain_kernel_is_waited_for_once(chain, monkeypatch):
    # The child loads the session's kernel from the cache (or compiles it) and exits; the
    # kernel is then this process's: no second child, and the same one compiled signature.
    pytest.importorskip("numba")
    from spinestab.forward import chain_simulate

    chain_simulate.compile_chain_forward(chain)
    assert not chain_simulate.compile_chain_forward_in_background(chain)  # has it already
    monkeypatch.setattr(chain_simulate, "_COMPILED", set())  # as in a new process
    assert chain_simulate.compile_chain_forward_in_background(chain)
    child = chain_simulate._BACKGROUND["kernel"]
    assert not chain_simulate.compile_chain_forward_in_background(chain)  # one child
    chain_simulate.compile_chain_forward(chain)
    assert chain_simulate._BACKGROUND == {} and child.exitcode == 0
    assert len(chain_simulate._chain_kernels.run_chain.signatures) == 1


def test_a_chain_sent_to_another_process_runs_the_senders_compiled_kernel(chain):
    # A pickled chain (a compile child's, a study worker's) has read-only arrays again, so
    # its runs have the numba types of the sender's and use the kernel the sender's disk
    # cache holds rather than another specialisation compiled for writeable tables.
    pytest.importorskip("numba")
    from spinestab.forward import chain_simulate

    kernel = chain_simulate._chain_kernels.run_chain
    t = np.array([0.0, 1e-3])
    z = np.zeros((2, N_CHAIN_DOF))
    a = np.zeros((2, chain.n_muscles))
    simulate_chain(chain, a, t, z, z, engine="numba")
    simulate_chain(pickle.loads(pickle.dumps(chain)), a, t, z, z, engine="numba")
    assert len(kernel.signatures) == 1


def test_the_kernel_compile_options_are_numbas_and_a_run_frees_what_it_allocates(chain):
    # The options of kernel_cache are numba's own (its type stubs do not list them): an
    # upgrade that drops one fails here, not with a KeyError at the import of a kernel. The
    # stage functions run without reference counts; every array the kernel allocates is
    # still freed at the end of the run (numba's allocation counters balance).
    pytest.importorskip("numba")
    from numba.core.cpu import CPUTargetOptions
    from numba.core.runtime import _nrt_python, rtsys

    from spinestab import kernel_cache

    for options in (
        kernel_cache.CALLED_FROM_PYTHON,
        kernel_cache.INTERNAL,
        kernel_cache.NO_REFCOUNT,
    ):
        assert all(hasattr(CPUTargetOptions, name) for name in options), options
    t = np.arange(21) * 1e-3
    z = np.zeros((t.size, N_CHAIN_DOF))
    a = np.full((t.size, chain.n_muscles), 0.05)
    reflex = reflex_gains(chain, gain=300.0)
    simulate_chain(chain, a, t, z, z, reflex=reflex, engine="numba")  # compiled or loaded
    was_on = _nrt_python.memsys_stats_enabled()
    _nrt_python.memsys_enable_stats()  # (NUMBA_NRT_STATS=1 at start-up)
    try:
        before = rtsys.get_allocation_stats()
        res = simulate_chain(chain, a, t, z, z, reflex=reflex, engine="numba")
        after = rtsys.get_allocation_stats()
    finally:
        if not was_on:
            _nrt_python.memsys_disable_stats()
    assert after.alloc - before.alloc > 0  # the run's work arrays
    assert after.alloc - before.alloc == after.free - before.free
    assert np.isfinite(res.q).all()


def test_the_kernel_reads_the_desired_lengths_of_the_feedforward_at_its_postures(chain):
    # The feed-forward's problems hold the path lengths at the desired postures: the kernel
    # takes them instead of computing them again, only when the postures are exactly
    # those; the run agrees with one from the same activations given raw (the kernel's own
    # lengths) to round-off.
    pytest.importorskip("numba")
    from spinestab.forward import chain_simulate
    from spinestab.forward.chain_simulate import planned_moment_S

    time, q, qd, qdd = rhythm_motion(chain, [10.0, 2.0, 1.0], 0.05, 1000.0)
    ff = chain_static_optimization(chain, q, qd, qdd, mode="rhythm")
    held = chain_simulate._desired_lengths(chain, ff, q)
    assert held is ff.problems.geometry.length
    np.testing.assert_allclose(held, chain_geometry(chain, q).length, rtol=1e-13)
    moved = q.copy()
    moved[7, 0] += 1e-12
    assert chain_simulate._desired_lengths(chain, ff, moved) is None
    assert chain_simulate._desired_lengths(chain, np.array(ff.activation), q) is None
    # Another chain of the same fascicles (its paths may differ): its own lengths.
    other = pickle.loads(pickle.dumps(chain))
    assert chain_simulate._desired_lengths(other, ff, q) is None
    assert not ff.problems.q.flags.writeable
    kw = dict(reflex=reflex_gains(chain, gain=300.0), perturbation=Perturbation.paper())
    a = simulate_chain(chain, ff, time, q, qd, engine="numba", **kw)
    raw = np.array(ff.activation)
    b = simulate_chain(
        chain, raw, time, q, qd, mode="rhythm", external_moment_S=planned_moment_S(ff),
        engine="numba", **kw,
    )  # fmt: skip
    assert np.abs(a.spindle_rate).max() > 0.0
    # The result's activations are read-only and kept as the run's feed-forward; a caller's
    # array is copied (it may change).
    assert not ff.activation.flags.writeable and a.feedforward_activation is ff.activation
    assert not pickle.loads(pickle.dumps(ff)).activation.flags.writeable  # (a worker's copy)
    assert b.feedforward_activation is not raw
    np.testing.assert_array_equal(b.feedforward_activation, raw)
    for name in ("q", "spindle_rate", "feedback_activation", "force"):
        x, y = getattr(a, name), getattr(b, name)
        np.testing.assert_allclose(x, y, rtol=0, atol=1e-10 * np.abs(y).max(), err_msg=name)


def test_desired_lengths_given_with_raw_activations_give_the_results_bits(chain):
    # A caller holding the feed-forward's activations and its lengths (a study's workers)
    # gets the bits of the run from the result itself; with substeps the lengths of the
    # fine grid are computed (the given ones are at the samples); a wrong shape is refused.
    pytest.importorskip("numba")
    from spinestab.forward.chain_simulate import planned_moment_S

    time, q, qd, qdd = rhythm_motion(chain, [10.0, 2.0, 1.0], 0.05, 1000.0)
    ff = chain_static_optimization(chain, q, qd, qdd, mode="rhythm")
    length = ff.problems.geometry.length
    kw = dict(reflex=reflex_gains(chain, gain=300.0), perturbation=Perturbation.paper())
    raw = dict(mode="rhythm", external_moment_S=planned_moment_S(ff))
    for engine in ("numba", "numpy"):
        a = simulate_chain(chain, ff, time, q, qd, engine=engine, **kw)
        b = simulate_chain(
            chain, np.array(ff.activation), time, q, qd, engine=engine, desired_length=length,
            **raw, **kw,
        )  # fmt: skip
        for name in ("q", "spindle_rate", "force"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    sub = dict(options=IntegratorOptions(substeps=2), engine="numba", **raw, **kw)
    c = simulate_chain(chain, np.array(ff.activation), time, q, qd, **sub)
    d = simulate_chain(chain, np.array(ff.activation), time, q, qd, desired_length=length, **sub)
    np.testing.assert_array_equal(c.spindle_rate, d.spindle_rate)
    with pytest.raises(InputError, match="desired_length must have shape"):
        simulate_chain(chain, ff, time, q, qd, desired_length=length[1:], **kw)
