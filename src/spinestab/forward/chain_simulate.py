r"""Forward dynamics of the lumbar chain driven by feed-forward activations and delayed
spindle reflexes: the single-joint forward simulation (:mod:`spinestab.forward.simulate`)
for the five-level chain of :mod:`spinestab.mechanics.chain`.

Equations of motion
-------------------
In the chain's coordinates ``q`` (15 level angles) Lagrange's equations read

.. math::
    M(q)\,\ddot q + h(q, \dot q) = Q_{mus} + Q_g(q) + Q_{pas}(q) + Q_{ext}(t, q)

with ``Q_mus = -sum_i F_i dL_i/dq`` (virtual work of the tensions), gravity, the discs'
``-K q`` and the external moments on the torso. The inverse dynamics of
:func:`spinestab.mechanics.chain_dynamics.level_dynamics` (outward/inward recursion) gives,
mapped to generalised forces (``E_j^T``, :func:`~spinestab.mechanics.chain_dynamics.
generalised_moment`), ``tau(q, qd, qdd) = M qdd + h - Q_g - Q_pas - Q_ext``. The forward
dynamics uses it twice (the composite, unit-acceleration method: Walker & Orin 1982;
Featherstone 2008, *Rigid Body Dynamics Algorithms*, §6.1): the bias
``tau0 = tau(q, qd, 0)`` and the columns of the mass matrix ``M C e_k = tau(q, 0, C e_k) -
tau(q, 0, 0)``, all in one batched call. In a reduced kinematic mode ``q = C r``
(:func:`~spinestab.mechanics.chain.mode_matrix`) the motion is that of the projected
equations ``C^T M C r'' = C^T (Q_mus - tau0)`` (d'Alembert's principle with the constraint
forces of the locked or coupled levels doing no virtual work along ``C``).

Muscles and reflexes
--------------------
Tensions from the actual lengths and lengthening velocities with the chain's Hill model,
``F = a f_max f_L f_V + f_max f_P`` (:func:`spinestab.mechanics.muscle.muscle_state`, as the
chain's static optimisation, :mod:`spinestab.mechanics.chain_problem`), with
``a = clip(a_ff + c r(t - tau), 0, 1)`` and ``r`` the spindle rate of paper eq. 3
(:func:`spinestab.forward.reflex.spindle_rate`) of every fascicle relative to its length
along the desired motion (homonymous feedback, one gain, c and delay per fascicle,
:func:`spinestab.forward.reflex.reflex_gains` accepts the chain).

Discretisation (that of :mod:`spinestab.forward.simulate`)
----------------------------------------------------------
Classical RK4 with ``h = dt / substeps``; spindle rates stored at the step points and the
delayed rate at a stage read by linear interpolation between them
(:func:`spinestab.forward.reflex.delay_taps`; rates before the start are 0); feed-forward
activations and the planned external moment linearly interpolated (or held) between
samples; desired lengths at sub-steps from the cubic Hermite interpolation of the desired
posture; the perturbation held over each step at its exact step average
(:func:`spinestab.forward.perturbation.step_average`), applied to the top body (L1 and the
torso), its direction fixed in that body (``frame="body"``) or in S (``"pelvis"``). The
state starts on the desired one at the first sample.

The planned external moment of a :class:`~spinestab.optimize.chain_static.ChainStaticResult`
(its ``external_moment_S``) stays fixed in S between samples.

Engines
-------
``engine="numpy"`` runs the reference below (the chain's own geometry, muscle and inverse
dynamics functions at every stage); ``"numba"`` (the default when numba imports) runs the
compiled loop of :mod:`spinestab.forward.chain_kernels`, which evaluates the same equations
(the mass matrix by composite rigid bodies, the bias by Newton-Euler) and agrees with the
reference to about 1e-12 (relative), a few hundred times faster
(``benchmarks/bench_chain_forward.py``). Its constant tables are built once per model.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from types import ModuleType

import numpy as np

from spinestab.conventions import GRAVITY, GRAVITY_DIRECTION_S
from spinestab.errors import InputError
from spinestab.forward.engine import (
    ENGINES,
    IntegratorOptions,
    _hermite_positions,
    _tap_reader,
    resample,
    resample_points,
    uniform_step,
)
from spinestab.forward.measures import ErrorMeasures, error_measures
from spinestab.forward.perturbation import Perturbation, step_average
from spinestab.forward.reflex import (
    SPINDLE_EXPONENT,
    STATIC_BRANCH_FACTOR,
    ReflexGains,
    checked_reflex,
    delay_taps,
    spindle_rate,
)
from spinestab.mechanics.chain import (
    MODES,
    N_CHAIN_DOF,
    N_LEVELS,
    ChainModel,
    mode_matrix,
    per_model,
)
from spinestab.mechanics.chain_dynamics import (
    LevelLoads,
    generalised_moment,
    level_dynamics,
    level_loads,
)
from spinestab.mechanics.chain_kinematics import chain_geometry
from spinestab.mechanics.muscle import muscle_state
from spinestab.optimize.chain_static import ChainStaticResult

#: The compiled chain kernel's module, or None (numba not installed).
_chain_kernels: ModuleType | None
try:
    from spinestab.forward import chain_kernels as _chain_kernels
except ImportError:  # numba not installed: the numpy engine only
    _chain_kernels = None

__all__ = [
    "ChainSimulationResult",
    "chain_acceleration",
    "compile_chain_forward",
    "compile_chain_forward_in_background",
    "simulate_chain",
]

#: RK4 stage positions within a step.
_THETAS = (0.0, 0.5, 1.0)
#: Largest distance of a desired posture from the mode's range (q = C r). [rad]
_RANGE_TOL = 1e-9


@dataclass(frozen=True)
class ChainSimulationResult:
    """One forward run of the chain, at the motion's samples (n samples, m fascicles).

    Every array is read-only.

    Attributes
    ----------
    model : ChainModel
    mode : the kinematic mode (``q = C r``, ``C`` = :attr:`mode_matrix`).
    mode_matrix : (15, d)
    reflex : ReflexGains used.
    perturbation : Perturbation or None.
    step : integration step h. [s]
    time : (n,) [s]
    q, qd, qdd : (n, 15)  actual level angles [rad], rates [rad/s], accelerations [rad/s^2].
    desired_q, desired_qd : (n, 15)  the desired motion's. [rad], [rad/s]
    position_error, velocity_error : (n, 15)  actual minus desired. [rad], [rad/s]
    feedforward_activation, feedback_activation, activation : (n, m)  a_ff, c r(t - tau)
        and clip(a_ff + a_fb, 0, 1). [-]
    spindle_rate : (n, m)  r(t) of eq. 3 (undelayed). [m·(m/s)^0.3]
    active_force, passive_force, force : (n, m)  tensions. [N]
    perturbation_moment_S : (n, 3)  perturbation applied over the step from each sample (its
        step average), S components. [N·m]
    loads : LevelLoads  compression and shears of every level along the actual motion. [N]
    """

    model: ChainModel
    mode: str
    mode_matrix: np.ndarray
    reflex: ReflexGains
    perturbation: Perturbation | None
    step: float
    time: np.ndarray
    q: np.ndarray
    desired_q: np.ndarray
    position_error: np.ndarray
    qd: np.ndarray
    desired_qd: np.ndarray
    velocity_error: np.ndarray
    qdd: np.ndarray
    feedforward_activation: np.ndarray
    feedback_activation: np.ndarray
    activation: np.ndarray
    spindle_rate: np.ndarray
    active_force: np.ndarray
    passive_force: np.ndarray
    force: np.ndarray
    perturbation_moment_S: np.ndarray
    loads: LevelLoads

    def __post_init__(self):
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, np.ndarray):
                v.setflags(write=False)
        for v in (self.loads.compression, self.loads.shear_anterior, self.loads.shear_right):
            v.setflags(write=False)

    def level_measures(self) -> ErrorMeasures:
        """:func:`~spinestab.forward.measures.error_measures` of every level's three angles,
        arrays of shape (5,) (L5-S1 first), SI (rad, rad/s)."""
        n = self.time.shape[0]

        def per_level(e):
            return np.swapaxes(e.reshape(n, N_LEVELS, 3), 0, 1)

        return error_measures(
            self.time, per_level(self.position_error), per_level(self.velocity_error)
        )

    def mode_measures(self) -> ErrorMeasures:
        """The error measures of the mode's coordinates ``r`` (a reduced mode's three angles,
        least squares ``r = C^+ q``; with independent levels, every level's at once is not
        a 3-vector: use :meth:`level_measures`). Floats, SI."""
        C = self.mode_matrix
        if C.shape[1] != 3:
            raise InputError(
                f"mode_measures: mode {self.mode!r} has {C.shape[1]} coordinates; "
                "allowed: a 3-coordinate mode (rhythm, l5s1)"
            )
        pinv = np.linalg.pinv(C)
        return error_measures(
            self.time, self.position_error @ pinv.T, self.velocity_error @ pinv.T
        ).item()


# --------------------------------------------------------------------------------------
# The equations of motion.
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class _Evaluation:
    """What one evaluation of the equations of motion yields (one posture)."""

    rdd: np.ndarray  # (d,) [rad/s^2]
    length: np.ndarray  # (m,) [m]
    velocity: np.ndarray  # (m,) [m/s]
    active: np.ndarray  # (m,) [N]
    passive: np.ndarray  # (m,) [N]
    R_top: np.ndarray  # (3, 3) rotation of the top body to S


def _muscle_terms(model: ChainModel, q: np.ndarray, qd: np.ndarray):
    """Geometry, lengthening velocity and the tension per activation and passive tension."""
    geom = chain_geometry(model, q[None])
    dLdq = geom.moment_arm[0]
    L = geom.length[0]
    Ld = dLdq @ qd
    state = muscle_state(
        L,
        Ld,
        f_max=model.f_max,
        optimal_length=model.optimal_length,
        passive_slack_length=model.passive_slack_length,
        params=model.params,
        derivatives=False,
    )
    return geom, dLdq, L, Ld, state


def _projected_acceleration(model: ChainModel, C: np.ndarray, q, qd, Q_mus, moment_S) -> np.ndarray:
    """``r''`` of ``C^T M C r'' = C^T (Q_mus - tau(q, qd, 0))`` (module docstring): one batched
    inverse dynamics of d + 2 frames gives the bias and the projected mass matrix."""
    d = C.shape[1]
    n = d + 2
    qs = np.broadcast_to(q, (n, N_CHAIN_DOF))
    qds = np.zeros((n, N_CHAIN_DOF))
    qds[0] = qd
    qdds = np.zeros((n, N_CHAIN_DOF))
    qdds[2:] = C.T
    ext = np.zeros((n, 3))
    ext[0] = moment_S
    dyn = level_dynamics(model, qs, qds, qdds, external_moment_S=ext)
    tau = generalised_moment(dyn.pose, dyn.required_muscle)  # (n, 15)
    # Columns M C e_k: tau(q, 0, C e_k) - tau(q, 0, 0) (frame 1 has no rate, no moment).
    MC = (tau[2:] - tau[1]).T  # (15, d)
    return np.linalg.solve(C.T @ MC, C.T @ (Q_mus - tau[0]))


def chain_acceleration(
    model: ChainModel, q, qd, force, *, mode: str = "independent", external_moment_S=None
) -> np.ndarray:
    """Generalised accelerations (15,) of the chain under fascicle tensions ``force`` (m,)
    [N] and a pure moment on the torso ``external_moment_S`` (3,) [N·m], at the posture ``q``
    and rates ``qd`` (15,) of the kinematic ``mode`` (``qdd = C r''``, module docstring).
    [rad/s^2]"""
    q = np.asarray(q, dtype=float).reshape(N_CHAIN_DOF)
    qd = np.asarray(qd, dtype=float).reshape(N_CHAIN_DOF)
    C = mode_matrix(model, mode)
    geom = chain_geometry(model, q[None])
    Q_mus = -geom.moment_arm[0].T @ np.asarray(force, dtype=float)
    ext = np.zeros(3) if external_moment_S is None else np.asarray(external_moment_S, float)
    return C @ _projected_acceleration(model, C, q, qd, Q_mus, ext)


# --------------------------------------------------------------------------------------
# Input checks.
# --------------------------------------------------------------------------------------


def _frames(name: str, x, n: int, width: int, what: str) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    if x.shape != (n, width):
        raise InputError(
            f"simulate_chain: {name} must have shape ({n}, {width}) ({what}), got {x.shape}"
        )
    if not np.isfinite(x).all():
        i, j = (int(v) for v in np.argwhere(~np.isfinite(x))[0])
        raise InputError(f"simulate_chain: {name}[{i}, {j}] must be finite, got {x[i, j]!r}")
    return x


def _check_range(name: str, x: np.ndarray, C: np.ndarray, pinv: np.ndarray, mode: str) -> None:
    """``x`` (n, 15) must lie in the range of ``C`` (q = C r; every posture when C has full
    rank 15; ``pinv``: C's pseudo-inverse)."""
    if C.shape[1] == N_CHAIN_DOF:
        return
    off = x - (x @ pinv.T) @ C.T
    worst = np.abs(off).max(axis=1)
    i = int(np.argmax(worst))
    if worst[i] > _RANGE_TOL:
        raise InputError(
            f"simulate_chain: {name} at sample {i} is not a posture of mode {mode!r} "
            f"(q = C r): off by {worst[i]:.3g} rad; allowed: at most {_RANGE_TOL:g}"
        )


def planned_moment_S(feedforward: ChainStaticResult) -> np.ndarray:
    """The pure moment on the torso that a chain static optimisation planned for, (n, 3) in
    S (its top level's disc frame turned back to S). [N·m]"""
    dyn = feedforward.problems.dynamics
    return np.einsum("nab,nb->na", dyn.pose.R[:, N_LEVELS], dyn.external[:, N_LEVELS - 1])


def _feedforward(model: ChainModel, feedforward, n: int, mode: str | None, external_moment_S):
    """(activation (n, m), mode, planned external moment (n, 3) in S)."""
    m = model.n_muscles
    if isinstance(feedforward, ChainStaticResult):
        if feedforward.model.n_muscles != m or feedforward.model.names != model.names:
            raise InputError(
                "simulate_chain: feedforward was computed for another chain "
                f"({feedforward.model.n_muscles} fascicles, this one {m})"
            )
        ff_mode = feedforward.problems.mode
        if mode is not None and mode != ff_mode:
            raise InputError(
                f"simulate_chain: mode {mode!r} differs from the feedforward's {ff_mode!r}"
            )
        if external_moment_S is not None:
            raise InputError(
                "simulate_chain: external_moment_S comes with the feedforward result; "
                "allowed: None with a ChainStaticResult"
            )
        a = _frames("feedforward activation", feedforward.activation, n, m, "samples, fascicles")
        return a, ff_mode, planned_moment_S(feedforward)
    mode = "independent" if mode is None else mode
    if mode not in MODES:
        raise InputError(f"simulate_chain: unknown mode {mode!r}; allowed: {', '.join(MODES)}")
    a = _frames("feedforward", feedforward, n, m, "samples, fascicles")
    if np.any((a < 0.0) | (a > 1.0)):
        i, j = (int(v) for v in np.argwhere((a < 0.0) | (a > 1.0))[0])
        raise InputError(
            f"simulate_chain: feedforward activation of {model.names[j]!r} at sample {i} is "
            f"{a[i, j]!r}; allowed: 0 to 1"
        )
    if external_moment_S is None:
        ext = np.zeros((n, 3))
    else:
        e = np.asarray(external_moment_S, dtype=float)
        ext = _frames(
            "external_moment_S",
            np.broadcast_to(e, (n, 3)) if e.shape == (3,) else e,
            n,
            3,
            "samples, S components",
        )
    return a, mode, ext


# --------------------------------------------------------------------------------------
# The integrator (numpy).
# --------------------------------------------------------------------------------------


def simulate_chain(
    model: ChainModel,
    feedforward,
    time,
    q,
    qd,
    *,
    reflex: ReflexGains | None = None,
    perturbation: Perturbation | None = None,
    mode: str | None = None,
    external_moment_S=None,
    options: IntegratorOptions | None = None,
    engine: str | None = None,
    desired_length=None,
) -> ChainSimulationResult:
    """The forward run of the chain from feed-forward activations with delayed spindle
    reflexes (module docstring).

    Parameters
    ----------
    model : ChainModel  (normally ``feedforward.model``).
    feedforward : a :class:`~spinestab.optimize.chain_static.ChainStaticResult` of the desired
        motion (its mode and planned external moment are used), or activations (n, m) [-]
        with ``mode`` and ``external_moment_S``.
    time : (n,)  uniformly sampled times of the desired motion. [s]
    q, qd : (n, 15)  desired level angles [rad] and rates [rad/s], postures of the mode
        (``q = C r``); the run starts at ``q[0], qd[0]``.
    mode : kinematic mode of raw activations (default ``independent``); with a result, None
        or its own mode.
    external_moment_S : (n, 3) or (3,)  planned pure moment on the torso, S, with raw
        activations. [N·m]
    reflex : :func:`spinestab.forward.reflex.reflex_gains` of the chain, or None (open loop).
    perturbation : :class:`~spinestab.forward.perturbation.Perturbation` on the top body.
    options : :class:`~spinestab.forward.engine.IntegratorOptions` (substeps, interpolation).
    engine : ``"numba"`` (the compiled kernel of :mod:`spinestab.forward.chain_kernels`,
        for chains of up to ``MAX_FASCICLES`` fascicles and ``MAX_SPANNING_SEGMENTS`` path
        segments spanning a level), ``"numpy"`` (the reference) or None: numba when it is
        installed and takes the chain.
    desired_length : (n, m)  the fascicles' path lengths at the desired postures ``q``, the
        spindles' reference [m], as a chain static optimisation at ``q`` holds them
        (``problems.geometry.length``; a feed-forward result built at exactly ``q`` gives
        its own without this). Used with one step per sample; with substeps, and when
        None, the lengths on the fine grid are computed.

    Returns
    -------
    ChainSimulationResult
    """
    if not isinstance(model, ChainModel):
        raise InputError(f"simulate_chain: model must be a ChainModel, got {type(model).__name__}")
    time = np.asarray(time, dtype=float)
    if time.ndim != 1:
        raise InputError(f"simulate_chain: time must have shape (n,), got {time.shape}")
    try:
        dt = uniform_step(time)
    except ValueError as exc:
        raise InputError(f"simulate_chain: {exc}") from None
    if dt <= 0.0:
        raise InputError(f"simulate_chain: time must increase, got a step of {dt!r} s")
    n = time.shape[0]
    q = _frames("q", q, n, N_CHAIN_DOF, "samples, level angles")
    qd = _frames("qd", qd, n, N_CHAIN_DOF, "samples, level rates")
    a_ff, mode, ext = _feedforward(model, feedforward, n, mode, external_moment_S)
    C = mode_matrix(model, mode)
    pinv = np.eye(N_CHAIN_DOF) if mode == "independent" else np.linalg.pinv(C)
    _check_range("q", q, C, pinv, mode)
    _check_range("qd", qd, C, pinv, mode)
    reflex = checked_reflex(model, reflex)
    if desired_length is not None:
        desired_length = _frames(
            "desired_length", desired_length, n, model.n_muscles, "samples, fascicles"
        )
    if perturbation is not None and not isinstance(perturbation, Perturbation):
        raise InputError(
            f"simulate_chain: perturbation must be a Perturbation, got "
            f"{type(perturbation).__name__}"
        )
    options = IntegratorOptions() if options is None else options
    if not isinstance(options, IntegratorOptions):
        raise InputError(
            f"simulate_chain: options must be IntegratorOptions, got {type(options).__name__}"
        )
    if engine is not None and engine not in ENGINES:
        raise InputError(f"simulate_chain: engine must be one of {ENGINES} or None, got {engine!r}")
    if engine == "numba" and _chain_kernels is None:
        raise InputError("simulate_chain: engine 'numba' needs numba (pip install numba)")
    too_big = _kernel_limit(model)
    if engine == "numba" and too_big:
        raise InputError(f"simulate_chain: engine 'numba' {too_big}; use engine 'numpy'")
    use_kernel = engine != "numpy" and _chain_kernels is not None and not too_big
    substeps = options.substeps
    h = options.step(dt)
    m = model.n_muscles
    K = (n - 1) * substeps

    q_fine = q if substeps == 1 else _hermite_positions(q, qd, dt, substeps)
    # Delay taps (a fascicle without feedback has no delay to honour, as the single joint).
    delay = np.where(reflex.gain == 0.0, np.maximum(reflex.delay, h), reflex.delay)
    try:
        taps = [delay_taps(delay, h, th) for th in _THETAS]
    except ValueError as exc:
        raise InputError(f"simulate_chain: {exc}") from None
    N = int(np.max(-taps[0].offset)) + 2

    p = Perturbation(magnitude=0.0) if perturbation is None else perturbation
    t_grid = time[0] + np.arange(K + 1) * h
    pulse = p.magnitude * step_average(p.shape, p.onset, p.duration, t_grid[:-1], t_grid[1:])
    r0, rd0 = pinv @ q[0], pinv @ qd[0]
    # The desired lengths given or held by the feed-forward (at the samples: one step each).
    held = None
    if substeps == 1:
        held = desired_length
        if held is None:
            held = _desired_lengths(model, feedforward, q)
    if use_kernel:
        rec = _run_kernel(
            _kernel_tables(model), C, a_ff, ext, q_fine, pulse, p, reflex, taps, N, h,
            substeps, options.interpolation, r0, rd0, held,
        )  # fmt: skip
        out_q, out_qd, out_qdd, out_pert, rate, feedback, activation, active, passive = rec[:9]
        force, last = rec[9:]
        # The kernel's reactions (``last``): the same force balance, at the step points.
        loads = LevelLoads(
            compression=last[..., 1], shear_anterior=-last[..., 0], shear_right=-last[..., 2]
        )
    else:
        # Inputs on the fine grid.
        a_pts, a_mid = resample(a_ff, substeps, options.interpolation)
        e_pts, e_mid = resample(ext, substeps, options.interpolation)
        l_d = chain_geometry(model, q_fine).length if held is None else held  # (K + 1, m)
        rec = [np.zeros((n, N_CHAIN_DOF)) for _ in range(3)]  # q, qd, qdd
        rec += [np.zeros((n, 3))]  # perturbation
        rec += [np.zeros((n, m)) for _ in range(5)]  # rate, feedback, activation, forces
        rec += [np.zeros((n, N_LEVELS, 3))]  # the fascicles' pull on the bodies above each level
        _run_numpy(
            model, C, a_pts, a_mid, e_pts, e_mid, l_d, pulse, p, reflex, taps, N, h,
            substeps, r0, rd0, rec,
        )  # fmt: skip
        out_q, out_qd, out_qdd, out_pert, rate, feedback, activation, active, passive, last = rec
        force = active + passive
        # Joint loads along the actual motion: inverse dynamics at the recorded states with
        # the fascicles' pull on the bodies above each level (``last``, disc frames).
        ext_rec = e_pts[::substeps] + out_pert
        dyn = level_dynamics(model, out_q, out_qd, out_qdd, external_moment_S=ext_rec)
        loads = level_loads(dyn, last)
    return ChainSimulationResult(
        model=model,
        mode=mode,
        mode_matrix=C,
        reflex=reflex,
        perturbation=perturbation,
        step=h,
        time=time.copy(),
        q=out_q,
        qd=out_qd,
        qdd=out_qdd,
        desired_q=q.copy(),
        desired_qd=qd.copy(),
        position_error=out_q - q,
        velocity_error=out_qd - qd,
        # (a result's read-only activations are kept as they are: it does not change them)
        feedforward_activation=a_ff if _kept(feedforward, a_ff) else a_ff.copy(),
        feedback_activation=feedback,
        activation=activation,
        spindle_rate=rate,
        active_force=active,
        passive_force=passive,
        force=force,
        perturbation_moment_S=out_pert,
        loads=loads,
    )


def _run_numpy(
    model, C, a_pts, a_mid, e_pts, e_mid, l_d, pulse, p, reflex, taps, N, h, substeps, r, rd, rec
) -> None:
    """The numpy reference: RK4 with the delayed reflex, filling ``rec`` at the samples."""
    m = model.n_muscles
    K = a_mid.shape[0]
    readers = [_tap_reader(t, 1, m, N) for t in taps]
    buf = np.zeros((N, 1, m))
    gain, c = reflex.gain, reflex.activation_per_rate
    body_frame = p.frame == "body"
    out_q, out_qd, out_qdd, out_pert, o_rate, o_fb, o_act, o_active, o_passive, o_pull = rec

    def stage(k, theta_i, r, rd, a_f, ext_S, first=False):
        qs, qds = C @ r, C @ rd
        geom, dLdq, L, Ld, state = _muscle_terms(model, qs, qds)
        if first:
            rate = spindle_rate(L, Ld, l_d[k], gain, continuous=reflex.continuous)
            buf[k % N, 0] = rate
        a_fb = c * readers[theta_i](buf, k)[0]
        a = np.clip(a_f + a_fb, 0.0, 1.0)
        active = a * state.active_per_activation
        F = active + state.passive
        pm = np.zeros(3)
        if k < K:
            pm = pulse[k] * (geom.pose.R[0, N_LEVELS] @ p.direction if body_frame else p.direction)
        Q_mus = -dLdq.T @ F
        rdd = _projected_acceleration(model, C, qs, qds, Q_mus, ext_S + pm)
        if first and k % substeps == 0:
            i = k // substeps
            out_q[i], out_qd[i], out_qdd[i], out_pert[i] = qs, qds, C @ rdd, pm
            o_rate[i], o_fb[i], o_act[i] = rate, a_fb, a
            o_active[i], o_passive[i] = active, state.passive
            o_pull[i] = np.einsum("m,mjk->jk", F, geom.level_pull[0])
        return rdd

    for k in range(K):
        k1a = stage(k, 0, r, rd, a_pts[k], e_pts[k], first=True)
        r2, rd2 = r + 0.5 * h * rd, rd + 0.5 * h * k1a
        k2a = stage(k, 1, r2, rd2, a_mid[k], e_mid[k])
        r3, rd3 = r + 0.5 * h * rd2, rd + 0.5 * h * k2a
        k3a = stage(k, 1, r3, rd3, a_mid[k], e_mid[k])
        r4, rd4 = r + h * rd3, rd + h * k3a
        k4a = stage(k, 2, r4, rd4, a_pts[k + 1], e_pts[k + 1])
        r = r + (h / 6.0) * (rd + 2.0 * rd2 + 2.0 * rd3 + rd4)
        rd = rd + (h / 6.0) * (k1a + 2.0 * k2a + 2.0 * k3a + k4a)
    stage(K, 0, r, rd, a_pts[K], e_pts[K], first=True)


def _kernel_limit(model: ChainModel) -> str:
    """Why the compiled kernel cannot run this chain (the strides of its flat arrays), or
    "" when it can."""
    if _chain_kernels is None:
        return ""
    seg_lo_pt, seg_hi_pt, _ = model.path_segments
    n_span = int(np.sum(model.point_body[seg_lo_pt] != model.point_body[seg_hi_pt]))
    if n_span > _chain_kernels.MAX_SPANNING_SEGMENTS:
        return (
            f"takes at most {_chain_kernels.MAX_SPANNING_SEGMENTS} path segments spanning a "
            f"level, this chain has {n_span}"
        )
    if model.n_muscles > _chain_kernels.MAX_FASCICLES:
        return (
            f"takes at most {_chain_kernels.MAX_FASCICLES} fascicles, this chain has "
            f"{model.n_muscles}"
        )
    return ""


@per_model
def _kernel_tables(model: ChainModel) -> tuple:
    """:func:`_build_kernel_tables` of ``model``, built on the first run of each model."""
    return _build_kernel_tables(model)


def _build_kernel_tables(model: ChainModel):
    """The chain's constant tables for :mod:`spinestab.forward.chain_kernels`: (geometry,
    bodies without the mode matrix, muscles), C-contiguous float64 and int64 arrays, built
    once per model (:data:`_TABLES`; the model is immutable). For the kernel's flat loops
    only the segments that span a level are tabulated, ordered by the pair of bodies they
    join (every segment naming its proximal point first), with their end points' offsets
    from their bodies' proximal level centres as rows x, y, z of the lower then the upper
    end, the runs of segments joining the same two bodies (first and end segment, the two
    bodies), and each segment's fascicle. A segment with both ends on one body keeps its
    length: the sum of those per fascicle is a constant of the model."""
    seg_lo_pt, seg_hi_pt, owner = model.path_segments
    b0, b1 = model.point_body[seg_lo_pt], model.point_body[seg_hi_pt]
    flip = b0 > b1
    lo = np.where(flip, seg_hi_pt, seg_lo_pt)
    hi = np.where(flip, seg_lo_pt, seg_hi_pt)
    b_lo, b_hi = np.minimum(b0, b1), np.maximum(b0, b1)
    body = model.point_body
    origin = np.where((body > 0)[:, None], model.joint_centre_S[np.maximum(body - 1, 0)], 0.0)
    rel = (model.point_S - origin).T
    same = b_lo == b_hi
    fixed = np.zeros(model.n_muscles)
    np.add.at(fixed, owner[same], np.sqrt(((rel[:, hi[same]] - rel[:, lo[same]]) ** 2).sum(0)))
    span = np.flatnonzero(~same)
    seg = span[np.lexsort((b_hi[span], b_lo[span]))]  # stable: by b_lo, then b_hi
    pair = np.stack([b_lo[seg], b_hi[seg]], axis=1)
    starts = np.flatnonzero(np.r_[True, np.any(pair[1:] != pair[:-1], axis=1)])
    ends = np.r_[starts[1:], seg.size]
    groups = np.column_stack([starts, ends, pair[starts]])
    par = model.params
    geometry = (
        _f64(model.joint_centre_S),
        _f64(np.vstack([rel[:, lo[seg]], rel[:, hi[seg]]])),
        _i64(groups),
        _i64(owner[seg]),
        _f64(fixed),
    )
    bodies = (
        _f64(model.mass),
        _f64(model.com_S - model.joint_centre_S),
        _f64(model.inertia_S),
        _f64(model.passive_stiffness.reshape(-1)),
        _f64(GRAVITY * GRAVITY_DIRECTION_S),
    )
    curve = [par.active_shape, par.passive_shape, par.passive_strain, par.af, par.flen]
    muscles = (
        _f64(model.f_max),
        _f64(model.optimal_length),
        _f64(model.passive_slack_length),
        _f64(par.max_velocity * model.optimal_length),
        _f64(curve + [np.expm1(par.passive_shape)]),
    )
    return geometry, bodies, muscles


def _f64(x) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=np.float64)


def _read_only_view(x: np.ndarray) -> np.ndarray:
    """A read-only view of ``x`` (the kernel's argument types do not depend on whether the
    caller's array is writeable: each type is a compiled specialisation of its own)."""
    v = x.view()
    v.setflags(write=False)
    return v


def _i64(x) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=np.int64)


def _kept(feedforward, a_ff: np.ndarray) -> bool:
    """Whether ``a_ff`` is a feed-forward result's own read-only activations."""
    return (
        isinstance(feedforward, ChainStaticResult)
        and a_ff is feedforward.activation
        and not a_ff.flags.writeable
    )


def _desired_lengths(model: ChainModel, feedforward, q_fine: np.ndarray) -> np.ndarray | None:
    """The path lengths at the fine grid's desired postures that a feed-forward result
    already holds (built for this very model, whose paths they are, at exactly these
    postures: the samples, one step per sample), else None."""
    if not isinstance(feedforward, ChainStaticResult) or feedforward.model is not model:
        return None
    problems = feedforward.problems
    if problems.q is None or not np.array_equal(problems.q, q_fine):
        return None
    return problems.geometry.length


def _run_kernel(
    tables, C, a_ff, ext, q_fine, pulse, p, reflex, taps, N, h, substeps, interpolation, r0,
    rd0, l_d=None,
):  # fmt: skip
    """The compiled kernel (:func:`spinestab.forward.chain_kernels.run_chain`) on the
    chain's ``tables`` (:func:`_kernel_tables`): the records at the samples, q, qd, qdd,
    perturbation, spindle rate, feedback, activation, active, passive and total tension,
    the levels' reactions (disc frames). The feed-forward and the planned moment are
    interpolated inside the kernel at the points of :func:`~spinestab.forward.engine.
    resample`; the desired lengths ``l_d`` (K + 1, m) are the feed-forward's own when it
    holds them (:func:`_desired_lengths`), else the kernel's path lengths."""
    assert _chain_kernels is not None
    geometry, bodies, muscles = tables
    f, i64 = _f64, _i64
    n, m = a_ff.shape
    i_pts, w_pts, i_mid, w_mid = resample_points(n, substeps, interpolation)
    if l_d is None:
        l_d = _chain_kernels.path_lengths(f(q_fine), *geometry)
    # A read-only view whoever holds the lengths (one kernel type; no copy of a result's).
    l_d = _read_only_view(f(l_d))
    reflex_t = (
        f(reflex.gain),
        f(reflex.activation_per_rate),
        i64(np.stack([t.offset for t in taps])),
        f(np.stack([t.weight for t in taps])),
        np.zeros((N, m)),
        bool(reflex.continuous),
        float(SPINDLE_EXPONENT),
        float(STATIC_BRANCH_FACTOR),
    )
    schedule = (
        float(h),
        int(substeps),
        _read_only_view(f(a_ff)),  # one array type for a result's and a caller's activations
        f(ext),
        i64(i_pts),
        f(w_pts),
        i64(i_mid),
        f(w_mid),
        interpolation == "zoh",
        l_d,
        f(pulse),
        f(p.direction),
        p.frame == "body",
        f(r0),
        f(rd0),
    )
    # Every record row is written by the kernel (each sample is a step point).
    rec = tuple(np.empty((n, N_CHAIN_DOF)) for _ in range(3))  # q, qd, qdd
    rec += (np.empty((n, 3)),)  # perturbation
    rec += tuple(np.empty((n, m)) for _ in range(6))  # rate, feedback, activation, forces
    rec += (np.empty((n, N_LEVELS, 3)),)  # the levels' reactions
    _chain_kernels.run_chain(geometry, (*bodies, f(C)), muscles, reflex_t, schedule, rec)
    return rec


# --------------------------------------------------------------------------------------
# Compiling the kernel up front, or in a child process beside other work.
# --------------------------------------------------------------------------------------

#: The child compiling the chain kernel (:func:`compile_chain_forward_in_background`), if any.
_BACKGROUND: dict = {}
#: Whether this process has compiled or loaded the chain kernel ("kernel" in it).
_COMPILED: set = set()


def compile_chain_forward(model: ChainModel) -> None:
    """Compile the chain's forward kernel (and the desired path lengths' kernel) or load
    them from numba's cache, by a run of one step at rest; nothing without numba or for a
    chain the kernel does not take. Every chain the kernel takes runs the one compiled
    signature. A compile started by :func:`compile_chain_forward_in_background` is waited
    for first (its result is then loaded from the cache)."""
    if _chain_kernels is None or _kernel_limit(model):
        return
    child = _BACKGROUND.pop("kernel", None)
    if child is not None:
        child.join()
    if "kernel" in _COMPILED:
        return
    zeros = np.zeros((2, N_CHAIN_DOF))
    from spinestab.compile_child import collector_paused

    with collector_paused():
        simulate_chain(
            model, np.zeros((2, model.n_muscles)), [0.0, 1e-3], zeros, zeros, engine="numba"
        )
    _COMPILED.add("kernel")


def compile_chain_forward_in_background(model: ChainModel) -> bool:
    """Start compiling the chain's forward kernel in a child process
    (:mod:`spinestab.compile_child`: about 26 s of one core after installation, a second
    with a warm cache), beside this process's static optimisation of the chain; the child
    writes numba's disk cache and :func:`compile_chain_forward` later waits for it.

    Returns whether a child was started: not without numba, without a disk cache, for a
    chain the kernel does not take, when one is already running, or when this process has
    the kernel already.
    """
    from spinestab.compile_child import child_program, start_child

    if _chain_kernels is None or _chain_kernels.CACHE_PROBLEM is not None:
        return False
    if _kernel_limit(model) or "kernel" in _BACKGROUND or "kernel" in _COMPILED:
        return False
    program = child_program("spinestab.forward.chain_simulate", "compile_chain_forward")
    child = start_child(program, model)
    if child is None:
        return False
    _BACKGROUND["kernel"] = child
    return True
