"""The forward integrator on plain arrays: RK4 with the delayed spindle reflex, batched over
runs, in numpy (the reference) or through the compiled kernels of
:mod:`spinestab.forward.kernels`.

The contract of the engine with its callers (:mod:`spinestab.forward.simulate`, which
documents the discretisation, and :mod:`spinestab.forward.sweep`):

* :class:`IntegratorOptions`: RK4 steps per motion sample interval and the interpolation of
  the feed-forward between samples (validated here, for every caller);
* :class:`Plant` (the model's constants), :class:`Schedule` (the inputs on the fine time grid,
  from :func:`schedule`) and :class:`Batch` (per-run reflex and perturbation parameters);
* :func:`integrate`, the one dispatcher to either engine, which returns
  :class:`Trajectories`;
* :func:`resolve_engine` (the engine an ``engine=None`` call uses) and
  :func:`compile_kernels` (compile the kernels, or load them from numba's cache, up front).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from types import ModuleType
from typing import TYPE_CHECKING

import numpy as np

from spinestab.conventions import GRAVITY, GRAVITY_DIRECTION_S
from spinestab.errors import SpinestabWarning
from spinestab.forward.perturbation import step_average
from spinestab.forward.reflex import (
    SPINDLE_EXPONENT,
    STATIC_BRANCH_FACTOR,
    delay_taps,
    spindle_rate,
)
from spinestab.mechanics import dynamics
from spinestab.mechanics.kinematics import muscle_geometry
from spinestab.mechanics.loads import posture_moment
from spinestab.mechanics.model import Model
from spinestab.mechanics.muscle import force_length, force_velocity, passive_force

if TYPE_CHECKING:
    from spinestab.optimize.static import StaticOptimizationResult

#: The compiled kernels' module, or None.
_forward_kernels: ModuleType | None
try:
    from spinestab.forward import kernels as _forward_kernels
except ImportError:  # numba not installed: the numpy engine only
    _forward_kernels = None

__all__ = [
    "ENGINES",
    "INTERPOLATIONS",
    "Batch",
    "IntegratorOptions",
    "Plant",
    "Schedule",
    "Trajectories",
    "compile_kernels",
    "compile_kernels_in_background",
    "compiling_in_background",
    "integrate",
    "resample",
    "resolve_engine",
    "schedule",
    "uniform_step",
]

#: Integration engines: the compiled kernel and the numpy reference (same results to ~1e-12).
ENGINES = ("numba", "numpy")
#: Feed-forward between motion samples: linear interpolation or zero-order hold.
INTERPOLATIONS = ("linear", "zoh")
#: RK4 stage positions within a step.
_THETAS = (0.0, 0.5, 1.0)
#: Steps per kernel call when progress is reported (numba engine).
_PROGRESS_BLOCK = 50
#: The (B, n, m) records of :attr:`Trajectories.muscles`.
_MUSCLE_RECORDS = (
    "spindle_rate",
    "feedback_activation",
    "activation",
    "active_force",
    "passive_force",
)


@dataclass(frozen=True)
class IntegratorOptions:
    """How the forward integrator steps (:func:`~spinestab.forward.simulate.simulate`,
    :func:`~spinestab.forward.sweep.sweep`; a scenario's ``[simulation]`` table).

    Attributes
    ----------
    substeps : RK4 steps per motion sample interval (``h = dt / substeps``), an integer >= 1.
    interpolation : ``"linear"`` or ``"zoh"`` (zero-order hold): the feed-forward activations
        and the planned external moment between motion samples.
    """

    substeps: int = 1
    interpolation: str = "linear"

    def __post_init__(self):
        if not (isinstance(self.substeps, (int, np.integer)) and self.substeps >= 1):
            raise ValueError(f"substeps must be an integer >= 1, got {self.substeps!r}")
        if self.interpolation not in INTERPOLATIONS:
            raise ValueError(
                f"interpolation must be one of {INTERPOLATIONS}, got {self.interpolation!r}"
            )
        object.__setattr__(self, "substeps", int(self.substeps))

    def step(self, dt: float) -> float:
        """The integration step h for motion samples ``dt`` apart. [s]"""
        return dt / self.substeps


# --------------------------------------------------------------------------------------
# The records of the contract.
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Plant:
    """State-independent constants of the model, prepared once (:meth:`from_model`)."""

    origin_S: np.ndarray  # (m, 3) [m]
    origin_S_rows: np.ndarray  # (3, m) the same, transposed [m]
    insertion_T: np.ndarray  # (m, 3) [m]
    insertion_T_rows: np.ndarray  # (3, m) the same, transposed [m]
    f_max: np.ndarray  # (m,) [N]
    optimal_length: np.ndarray  # (m,) [m]
    slack_length: np.ndarray  # (m,) [m]
    model: Model

    @classmethod
    def from_model(cls, model: Model) -> Plant:
        m = model.muscles
        return cls(
            m.origin_S,
            np.ascontiguousarray(m.origin_S.T),
            m.insertion_T,
            np.ascontiguousarray(m.insertion_T.T),
            model.f_max,
            m.optimal_length,
            m.passive_slack_length,
            model,
        )


@dataclass(frozen=True)
class Schedule:
    """Everything the integrator reads by time index (fine grid of K steps, size K + 1)."""

    h: float
    record_stride: int
    a_ff: np.ndarray  # (K + 1, m) at step points
    a_ff_half: np.ndarray  # (K, m) at mid-steps
    ext_T: np.ndarray  # (K + 1, 3) planned external moment, T [N·m]; (K + 1, 15) when loads
    #                    depend on the posture: then also their P (9) and M_S (3), see
    #                    :func:`load_columns`
    ext_half_T: np.ndarray  # (K, 3) or (K, 15)
    l_d: np.ndarray  # (K + 1, m) desired lengths [m]
    q0: np.ndarray  # (3,)
    qd0: np.ndarray  # (3,)
    load_force: np.ndarray | None = None  # (K + 1, 6) the loads' force on the trunk besides
    #                    its weight at step points: the part fixed in S (S components) and
    #                    the part fixed in T (:func:`load_force_columns`); None: no loads


@dataclass(frozen=True)
class Batch:
    """Per-run parameters, leading axis B."""

    gain: np.ndarray  # (B, m)
    activation_per_rate: np.ndarray  # (B, m)
    delay: np.ndarray  # (B, m) [s]
    continuous: bool
    pert_magnitude: np.ndarray  # (B,) [N·m]
    pert_onset: np.ndarray  # (B,) [s]
    pert_duration: np.ndarray  # (B,) [s]
    pert_direction: np.ndarray  # (B, 3) unit
    pert_shape: str
    pert_frame: str


@dataclass(frozen=True)
class Trajectories:
    """What :func:`integrate` returns, sampled every ``record_stride`` steps (n samples)."""

    q: np.ndarray  # (B, n, 3)
    qd: np.ndarray
    qdd: np.ndarray
    pert_moment_T: np.ndarray  # (B, n, 3) perturbation applied over the step from each sample
    peak_feedback: np.ndarray  # (B, m)
    muscles: dict | None  # (B, n, m) arrays when recorded, plus pull_T (B, n, 3) and,
    #                            from the numba engine, the L5-S1 reaction reaction_T (B, n, 3)
    group_feedback: np.ndarray | None = None  # (B, n, G) group means of the feedback
    #                            activation, when group weights were given
    peak_compression: np.ndarray | None = None  # (B,) largest L5-S1 compression over the
    #                            run's step points [N]
    peak_shear: np.ndarray | None = None  # (B,) largest total shear there [N]


# --------------------------------------------------------------------------------------
# Schedules: the inputs on the fine time grid.
# --------------------------------------------------------------------------------------


def uniform_step(time: np.ndarray) -> float:
    """The sampling interval of uniformly sampled times (ValueError otherwise). [s]"""
    if time.size < 2:
        raise ValueError(f"the motion needs at least 2 samples, got {time.size}")
    dt = np.diff(time)
    off = np.abs(dt - dt[0])
    # np.allclose(dt, dt[0], rtol=1e-9, atol=1e-12) written out (23 against 3 us)
    if not off.max() <= 1e-12 + 1e-9 * abs(dt[0]):
        k = int(np.argmax(off))
        raise ValueError(
            f"forward simulation needs uniformly sampled motion; interval {k} is "
            f"{dt[k]!r} s, the first {dt[0]!r} s"
        )
    return float(dt[0])


def resample_points(n: int, substeps: int, interpolation: str):
    """Where :func:`resample` reads n samples: for the fine step points (K + 1) and the
    mid-steps (K), the sample index i and the weight w of sample i + 1 (the value is
    ``(1 - w) x_i + w x_{i+1}``; ``"zoh"``: ``x_i``, w = 0)."""
    x_pts = np.arange((n - 1) * substeps + 1) / substeps  # sample units
    x_mid = (np.arange((n - 1) * substeps) + 0.5) / substeps

    def at(x):
        i = np.minimum(np.floor(x + 1e-12).astype(int), n - 1)
        if interpolation == "zoh":
            return i, np.zeros(x.shape)
        i = np.minimum(i, n - 2)
        return i, x - i

    return (*at(x_pts), *at(x_mid))


def resample(samples: np.ndarray, substeps: int, interpolation: str):
    """Values at the fine step points (K + 1) and mid-steps (K) from samples (n, ...)."""
    i_pts, w_pts, i_mid, w_mid = resample_points(samples.shape[0], substeps, interpolation)

    def at(i, w):
        if interpolation == "zoh":
            return samples[i]
        w = w.reshape((-1,) + (1,) * (samples.ndim - 1))
        return (1.0 - w) * samples[i] + w * samples[i + 1]

    return at(i_pts, w_pts), at(i_mid, w_mid)


def _hermite_positions(q, qd, dt: float, substeps: int) -> np.ndarray:
    """Cubic Hermite interpolation of q on (q, qdot) samples at the fine step points (K+1, 3)."""
    n = q.shape[0]
    x = np.arange((n - 1) * substeps + 1) / substeps
    i = np.minimum(np.floor(x + 1e-12).astype(int), n - 2)
    u = (x - i)[:, None]
    h00, h10 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u
    h01, h11 = -2 * u**3 + 3 * u**2, u**3 - u**2
    return h00 * q[i] + h10 * dt * qd[i] + h01 * q[i + 1] + h11 * dt * qd[i + 1]


def schedule(
    model: Model, feedforward: StaticOptimizationResult, options: IntegratorOptions
) -> Schedule:
    """The inputs of a forward run on the fine time grid of ``options``: feed-forward
    activations and planned external moment at step points and mid-steps, desired lengths
    at step points, and the initial state (the motion's first sample)."""
    # Imported here: the optimisation (and scipy.optimize with it) is not needed to
    # compile or load the kernels, which a child of `spinestab reproduce` does first.
    from spinestab.optimize.static import StaticOptimizationResult

    if not isinstance(feedforward, StaticOptimizationResult):
        hint = (
            " (for a stability-constrained result pass its .stable or .plain)"
            if hasattr(feedforward, "stable")
            else ""
        )
        raise TypeError(
            f"feedforward must be a StaticOptimizationResult, got "
            f"{type(feedforward).__name__}{hint}"
        )
    if not isinstance(options, IntegratorOptions):
        raise TypeError(f"options must be IntegratorOptions, got {type(options).__name__}")
    if feedforward.activation.shape[1] != model.n_muscles:
        raise ValueError(
            f"feedforward has {feedforward.activation.shape[1]} muscles, the model "
            f"{model.n_muscles}"
        )
    substeps, interpolation = options.substeps, options.interpolation
    motion = feedforward.motion
    dt = uniform_step(motion.time)
    a_pts, a_mid = resample(feedforward.activation, substeps, interpolation)
    e_pts, e_mid = resample(load_columns(feedforward.frames), substeps, interpolation)
    forces = load_force_columns(feedforward.frames)
    f_pts = None if forces is None else resample(forces, substeps, interpolation)[0]
    if substeps == 1 and model is feedforward.model:
        l_d = np.asarray(feedforward.frames.geometry.length)
    else:
        q_fine = _hermite_positions(motion.q, motion.qd, dt, substeps)
        l_d = muscle_geometry(
            model.muscles.origin_S, model.muscles.insertion_T, q_fine, second_derivatives=False
        ).length
    return Schedule(
        h=options.step(dt),
        record_stride=substeps,
        a_ff=a_pts,
        a_ff_half=a_mid,
        ext_T=e_pts,
        ext_half_T=e_mid,
        l_d=l_d,
        q0=motion.q[0].copy(),
        qd0=motion.qd[0].copy(),
        load_force=f_pts,
    )


# --------------------------------------------------------------------------------------
# The numpy reference, batched over runs (leading axis B) and muscles.
# --------------------------------------------------------------------------------------


def _geometry(plant: Plant, q: np.ndarray, qd: np.ndarray):
    """Rotation, lengths, lengthening velocities and moment directions, batched (B, ...).

    With spatial (S-frame) rotation axes ``a_k`` of the Cardan angles (``dR/dq_k = [a_k]x R``)
    the moment arm is ``dL/dq_k = a_k . (O x p) / L`` (p = R p_TI), so
    ``Ldot = ((O x p) / L) . omega_S`` with ``omega_S = sum_k a_k qdot_k``, and the moment of
    a tension F about L5-S1 is ``F (p x O) / L`` in S (paper eq. 4 mapped to the body frame:
    ``-B^T (dL/dq)^T F = R^T sum F (p x O) / L``). Equal to
    :func:`spinestab.mechanics.kinematics.muscle_geometry` (tested).

    Returns R (B, 3, 3), L (B, m), Ldot (B, m), n_S = (p x O) / L (B, 3, m), p (B, 3, m).
    """
    c, s = np.cos(q), np.sin(q)
    c0, c1, c2 = c[:, 0], c[:, 1], c[:, 2]
    s0, s1, s2 = s[:, 0], s[:, 1], s[:, 2]
    R = np.empty((q.shape[0], 3, 3))
    # R = Rz(q0) Rx(q1) Ry(q2), written out.
    R[:, 0, 0] = c0 * c2 - s0 * s1 * s2
    R[:, 0, 1] = -s0 * c1
    R[:, 0, 2] = c0 * s2 + s0 * s1 * c2
    R[:, 1, 0] = s0 * c2 + c0 * s1 * s2
    R[:, 1, 1] = c0 * c1
    R[:, 1, 2] = s0 * s2 - c0 * s1 * c2
    R[:, 2, 0] = -c1 * s2
    R[:, 2, 1] = s1
    R[:, 2, 2] = c1 * c2
    # Spatial angular velocity: a0 = e_z, a1 = Rz e_x, a2 = Rz Rx e_y.
    omega = np.stack(
        [
            c0 * qd[:, 1] - s0 * c1 * qd[:, 2],
            s0 * qd[:, 1] + c0 * c1 * qd[:, 2],
            qd[:, 0] + s1 * qd[:, 2],
        ],
        axis=1,
    )
    # Components on the middle axis, (B, 3, m): each component is one contiguous row, so the
    # cross product and norms below are a few passes over (B, m) arrays.
    B = q.shape[0]
    p = (R.reshape(3 * B, 3) @ plant.insertion_T_rows).reshape(B, 3, -1)  # one GEMM
    O = plant.origin_S_rows
    d = p - O
    L = np.sqrt(d[:, 0] ** 2 + d[:, 1] ** 2 + d[:, 2] ** 2)
    inv_L = 1.0 / L
    n_S = np.empty_like(p)  # (p x O) / L
    n_S[:, 0] = (p[:, 1] * O[2] - p[:, 2] * O[1]) * inv_L
    n_S[:, 1] = (p[:, 2] * O[0] - p[:, 0] * O[2]) * inv_L
    n_S[:, 2] = (p[:, 0] * O[1] - p[:, 1] * O[0]) * inv_L
    Ldot = -(
        n_S[:, 0] * omega[:, 0, None]
        + n_S[:, 1] * omega[:, 1, None]
        + n_S[:, 2] * omega[:, 2, None]
    )
    return R, L, Ldot, n_S, p


def _forces(plant: Plant, L, Ldot, activation):
    """Active and passive tension (B, m) at the actual lengths and velocities. [N]

    Paper eq. 2, ``F = f_max (a f_L f_V + f_P)``, with the curves of
    :mod:`spinestab.mechanics.muscle` (the same as
    :func:`spinestab.mechanics.muscle.muscle_state` without its derivatives; tested).
    """
    p = plant.model.params
    l0 = plant.optimal_length
    fl = force_length(L / l0, p)[0]
    fv = force_velocity(Ldot / (p.max_velocity * l0), p)[0]
    fp = passive_force((L - plant.slack_length) / l0, p)[0]
    return activation * (plant.f_max * fl * fv), plant.f_max * fp


def _acceleration(plant: Plant, q, qd, R, n_S, force, moment_T):
    """qddot (B, 3) from tensions (B, m) and other applied body-frame moments (B, 3)."""
    tau_S = (n_S @ force[:, :, None])[:, :, 0]
    tau_T = np.einsum("bji,bj->bi", R, tau_S)  # R^T tau_S
    return dynamics.generalised_acceleration(plant.model.body, q, qd, tau_T + moment_T)


_EPS = np.zeros((3, 3, 3))
_EPS[0, 1, 2] = _EPS[1, 2, 0] = _EPS[2, 0, 1] = 1.0
_EPS[0, 2, 1] = _EPS[2, 1, 0] = _EPS[1, 0, 2] = -1.0


def load_columns(frames) -> np.ndarray:
    """The schedule's external-moment columns at the motion's samples: (n, 3) with the
    planned external moment when no load depends on the posture, else (n, 15): the part of
    the load moment fixed in T, then the lever ``P`` of the ground-direction forces (9,
    row-major) and the ground-fixed masses' ``M_S`` (3), from which the integrator forms
    ``eps_abc (P R)_bc + R^T M_S`` at the actual posture
    (:func:`spinestab.mechanics.loads.posture_moment`)."""
    ext = np.asarray(frames.external_moment_T)
    lf = frames.loads
    if lf is None or (not np.any(lf.lever) and not np.any(lf.ground_moment_S)):
        return ext
    n = ext.shape[0]
    fixed = ext - posture_moment(lf, frames.motion.q)
    return np.concatenate([fixed, lf.lever.reshape(n, 9), lf.ground_moment_S], axis=1)


def load_force_columns(frames) -> np.ndarray | None:
    """The loads' force on the trunk besides its weight at the motion's samples, (n, 6):
    the part fixed in S (S components) and the part fixed in T, from which the integrator
    forms ``R^T F_S + F_T`` at the actual posture
    (:meth:`spinestab.mechanics.loads.LoadFrames.force_at`); None without loads."""
    lf = frames.loads
    if lf is None:
        return None
    return np.concatenate([lf.ground_force_S, lf.trunk_force_T], axis=1)


def applied_moment(ext, R):
    """The external moment (B, 3) from a schedule row (3,) or (15,) at rotations R (B, 3, 3)."""
    if ext.shape[-1] == 3:
        return ext
    P, M = ext[3:12].reshape(3, 3), ext[12:15]
    return ext[:3] + np.einsum("abc,bd,ndc->na", _EPS, P, R) + np.einsum("nba,b->na", R, M)


def _tap_reader(taps, B: int, m: int, N: int):
    """A function k -> delayed values (B, m) from the ring buffer (N, B, m)."""
    j, w = taps.offset, taps.weight
    uniform = np.all(j == j.flat[0]) and np.all(w == w.flat[0])
    if uniform:
        j0, w0 = int(j.flat[0]), float(w.flat[0])
        if w0 == 0.0:
            return lambda buf, k: buf[(k + j0) % N]
        return lambda buf, k: (1.0 - w0) * buf[(k + j0) % N] + w0 * buf[(k + j0 + 1) % N]
    base = np.arange(B * m).reshape(B, m)
    jj = np.broadcast_to(j, (B, m))
    ww = np.broadcast_to(w, (B, m))

    def read(buf, k):
        flat = buf.reshape(-1)
        i0 = ((k + jj) % N) * (B * m) + base
        i1 = ((k + jj + 1) % N) * (B * m) + base
        return (1.0 - ww) * flat[i0] + ww * flat[i1]

    return read


def _step_inputs(sched: Schedule, batch: Batch):
    """Sizes, delay taps, history length and perturbation step averages of a batch.

    Returns K, B, m, n_rec, taps (one per stage position), N and pulse (K, B) [N·m].
    """
    h = sched.h
    K = sched.a_ff_half.shape[0]
    B, m = batch.gain.shape
    n_rec = K // sched.record_stride + 1
    # A muscle without feedback (g = 0) has no delay to honour: one step keeps its taps valid
    # at any step size (its delayed rate is zero whatever the delay).
    delay = np.where(
        np.broadcast_to(batch.gain, (B, m)) == 0.0, np.maximum(batch.delay, h), batch.delay
    )
    taps = [delay_taps(delay, h, th) for th in _THETAS]
    N = int(np.max(-taps[0].offset)) + 2
    # Exact step averages of the perturbation pulses, (K, B), times the magnitude.
    t_grid = np.arange(K + 1) * h
    pulse = batch.pert_magnitude * step_average(
        batch.pert_shape, batch.pert_onset, batch.pert_duration, t_grid[:-1, None], t_grid[1:, None]
    )
    return K, B, m, n_rec, taps, N, pulse


def _integrate_numpy(
    plant: Plant,
    sched: Schedule,
    batch: Batch,
    *,
    record_muscles: bool,
    progress=None,
    group_weights: np.ndarray | None = None,
) -> Trajectories:
    """The numpy reference: RK4 with the delayed reflex for B runs at once, each step on
    (B, ...) arrays (see :func:`integrate`)."""
    h = sched.h
    stride = sched.record_stride
    K, B, m, n_rec, taps, N, pulse = _step_inputs(sched, batch)
    readers = [_tap_reader(t, B, m, N) for t in taps]
    buf = np.zeros((N, B, m))
    c = batch.activation_per_rate
    body_frame = batch.pert_frame == "body"

    q = np.broadcast_to(sched.q0, (B, 3)).copy()
    qd = np.broadcast_to(sched.qd0, (B, 3)).copy()
    out_q = np.empty((B, n_rec, 3))
    out_qd = np.empty((B, n_rec, 3))
    out_qdd = np.empty((B, n_rec, 3))
    out_pert = np.zeros((B, n_rec, 3))
    peak = np.zeros((B, m))
    # Running peaks of the L5-S1 compression and total shear over the step points.
    peak_c = np.full(B, -np.inf)
    peak_s = np.full(B, -np.inf)
    body = plant.model.body
    rec = None
    if record_muscles:
        rec = {name: np.empty((B, n_rec, m)) for name in _MUSCLE_RECORDS}
        rec["pull_T"] = np.empty((B, n_rec, 3))
    groups = None if group_weights is None else np.empty((B, n_rec, group_weights.shape[1]))

    def pert_T(k, R):
        if k >= K:
            return np.zeros((B, 3))
        v = pulse[k][:, None] * batch.pert_direction
        return v if body_frame else np.einsum("bji,bj->bi", R, v)

    def stage(k, theta_i, qs, qds, a_ff, ext_T, first=False):
        R, L, Ldot, n_S, p = _geometry(plant, qs, qds)
        if first:
            r = spindle_rate(L, Ldot, sched.l_d[k], batch.gain, continuous=batch.continuous)
            buf[k % N] = r
        a_fb = c * readers[theta_i](buf, k)
        a = np.clip(a_ff + a_fb, 0.0, 1.0)
        active, passive = _forces(plant, L, Ldot, a)
        pm = pert_T(k, R)
        acc = _acceleration(plant, qs, qds, R, n_S, active + passive, applied_moment(ext_T, R) + pm)
        if first:
            np.maximum(peak, a_fb, out=peak)
            # Pull on the trunk in T: R^T (O - p) / L per muscle, weighted by tension.
            u_S = (plant.origin_S_rows - p) / L[:, None, :]
            pull_S = (u_S @ (active + passive)[:, :, None])[:, :, 0]
            pull_T = np.einsum("bji,bj->bi", R, pull_S)
            f_ext = None
            if sched.load_force is not None:
                row = sched.load_force[k]
                f_ext = np.einsum("nba,b->na", R, row[:3]) + row[3:]
            load = dynamics.joint_load(body, qs, qds, acc, pull_T, f_ext)
            np.maximum(peak_c, load.compression, out=peak_c)
            np.maximum(peak_s, dynamics.total_shear(load), out=peak_s)
            if k % stride == 0:
                i = k // stride
                out_q[:, i], out_qd[:, i], out_qdd[:, i], out_pert[:, i] = qs, qds, acc, pm
                if groups is not None:
                    groups[:, i] = a_fb @ group_weights
                if rec is not None:
                    rec["spindle_rate"][:, i] = r
                    rec["feedback_activation"][:, i] = a_fb
                    rec["activation"][:, i] = a
                    rec["active_force"][:, i] = active
                    rec["passive_force"][:, i] = passive
                    rec["pull_T"][:, i] = pull_T
        return acc

    for k in range(K):
        k1a = stage(k, 0, q, qd, sched.a_ff[k], sched.ext_T[k], first=True)
        k1v = qd
        q2, qd2 = q + 0.5 * h * k1v, qd + 0.5 * h * k1a
        k2a = stage(k, 1, q2, qd2, sched.a_ff_half[k], sched.ext_half_T[k])
        q3, qd3 = q + 0.5 * h * qd2, qd + 0.5 * h * k2a
        k3a = stage(k, 1, q3, qd3, sched.a_ff_half[k], sched.ext_half_T[k])
        q4, qd4 = q + h * qd3, qd + h * k3a
        k4a = stage(k, 2, q4, qd4, sched.a_ff[k + 1], sched.ext_T[k + 1])
        q = q + (h / 6.0) * (k1v + 2.0 * qd2 + 2.0 * qd3 + qd4)
        qd = qd + (h / 6.0) * (k1a + 2.0 * k2a + 2.0 * k3a + k4a)
        if progress is not None:
            progress(k + 1, K)
    # The last sample: record the state and its accelerations (no step follows it).
    stage(K, 0, q, qd, sched.a_ff[K], sched.ext_T[K], first=True)
    return Trajectories(
        q=out_q,
        qd=out_qd,
        qdd=out_qdd,
        pert_moment_T=out_pert,
        peak_feedback=peak,
        muscles=rec,
        group_feedback=groups,
        peak_compression=peak_c,
        peak_shear=peak_s,
    )


# --------------------------------------------------------------------------------------
# The compiled engine: the kernels' records, built here and only here.
# --------------------------------------------------------------------------------------


def _records(
    plant: Plant,
    sched: Schedule,
    batch: Batch,
    *,
    record_muscles: bool,
    group_weights: np.ndarray | None = None,
):
    """The :mod:`~spinestab.forward.kernels` records of a batch: Constants, Inputs, State and
    Outputs, every array C-contiguous and writable and every scalar a Python bool, int or
    float, so that every call has the kernels' one compiled signature."""
    fk = _forward_kernels
    assert fk is not None  # the numba engine runs only when the kernels imported
    K, B, m, n_rec, taps, N, pulse = _step_inputs(sched, batch)
    model = plant.model
    p, body = model.params, model.body

    def arr(x, dtype=np.float64):
        return np.array(x, dtype=dtype, order="C")

    const = fk.Constants(
        table=fk.muscle_table(
            arr(plant.origin_S),
            arr(plant.insertion_T),
            arr(plant.f_max),
            arr(plant.optimal_length),
            arr(plant.slack_length),
            float(p.max_velocity),
        ),
        n_muscles=int(m),
        curve=arr(
            [
                p.active_shape,
                p.passive_shape,
                p.passive_strain,
                p.max_velocity,
                p.af,
                p.flen,
                np.expm1(p.passive_shape),
            ]
        ),
        mass_com=arr(np.concatenate([[body.mass], body.com_T])),
        inertia=arr(body.inertia_T),
        gravity_S=arr(GRAVITY * GRAVITY_DIRECTION_S),
        spindle_exponent=float(SPINDLE_EXPONENT),
        static_branch_factor=float(STATIC_BRANCH_FACTOR),
        group_weights=arr(np.zeros((m, 0)) if group_weights is None else group_weights),
    )
    inputs = fk.Inputs(
        h=float(sched.h),
        stride=int(sched.record_stride),
        a_ff=arr(sched.a_ff),
        a_ff_half=arr(sched.a_ff_half),
        ext_T=arr(sched.ext_T),
        ext_half_T=arr(sched.ext_half_T),
        l_d=arr(sched.l_d),
        gain=arr(np.broadcast_to(batch.gain, (B, m))),
        rate_to_act=arr(np.broadcast_to(batch.activation_per_rate, (B, m))),
        tap_offset=arr(np.stack([np.broadcast_to(t.offset, (B, m)) for t in taps]), np.int64),
        tap_weight=arr(np.stack([np.broadcast_to(t.weight, (B, m)) for t in taps])),
        continuous=bool(batch.continuous),
        pulse=arr(pulse.T),
        direction=arr(np.broadcast_to(batch.pert_direction, (B, 3))),
        body_frame=batch.pert_frame == "body",
        record=bool(record_muscles),
        load_force=arr(np.zeros((K + 1, 6)) if sched.load_force is None else sched.load_force),
    )
    state = fk.State(
        q=arr(np.broadcast_to(sched.q0, (B, 3))),
        qd=arr(np.broadcast_to(sched.qd0, (B, 3))),
        buf=np.zeros((B, N, m)),
        peak=np.zeros((B, m)),
        peak_load=np.full((B, 2), -np.inf),
    )
    n_m = n_rec if record_muscles else 0
    outputs = fk.Outputs(
        *(np.zeros((B, n_rec, 3)) for _ in range(4)),  # q, qd, qdd, perturbation
        *(np.zeros((B, n_m, m)) for _ in range(5)),  # the muscle records
        *(np.zeros((B, n_m, 3)) for _ in range(2)),  # pull_T, reaction_T
        np.zeros(
            (B, n_rec, const.group_weights.shape[1]) if group_weights is not None else (B, 0, 0)
        ),
    )
    return const, inputs, state, outputs


def _integrate_numba(
    plant: Plant,
    sched: Schedule,
    batch: Batch,
    *,
    record_muscles: bool,
    progress=None,
    threads: int = 1,
    group_weights: np.ndarray | None = None,
) -> Trajectories:
    """:func:`_integrate_numpy` by the compiled kernels: the same arithmetic in another order
    (see :mod:`spinestab.forward.kernels`)."""
    fk = _forward_kernels
    assert fk is not None  # the numba engine runs only when the kernels imported
    const, inputs, state, out = _records(
        plant, sched, batch, record_muscles=record_muscles, group_weights=group_weights
    )
    K = inputs.a_ff_half.shape[0]
    runs = inputs.gain.shape[0]
    drivers = fk.kernels_for(const.n_muscles)
    if threads > 1:
        kernel = drivers.parallel
        before = fk.get_num_threads()
        fk.set_num_threads(min(int(threads), fk.MAX_THREADS))
    else:
        kernel, before = drivers.serial, None
    try:
        block = K if progress is None else max(1, min(K, _PROGRESS_BLOCK))
        for k0 in range(0, K, block):
            k1 = min(K, k0 + block)
            kernel(0, runs, int(k0), int(k1), const, inputs, state, out)
            if progress is not None:
                progress(k1, K)
    finally:
        if before is not None:
            fk.set_num_threads(before)
    muscles = None
    if record_muscles:
        muscles = {name: getattr(out, name) for name in (*_MUSCLE_RECORDS, "pull_T", "reaction_T")}
    return Trajectories(
        q=out.q,
        qd=out.qd,
        qdd=out.qdd,
        pert_moment_T=out.perturbation,
        peak_feedback=state.peak,
        muscles=muscles,
        group_feedback=out.group_feedback if group_weights is not None else None,
        peak_compression=state.peak_load[:, 0].copy(),
        peak_shear=state.peak_load[:, 1].copy(),
    )


# --------------------------------------------------------------------------------------
# The dispatcher.
# --------------------------------------------------------------------------------------


def resolve_engine(engine: str | None) -> str:
    """The engine to use: ``engine``, or numba when it imports (numpy with a warning if not)."""
    if engine is not None and engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES} or None, got {engine!r}")
    if engine == "numpy":
        return engine
    if _forward_kernels is None:
        warnings.warn(
            "numba is not installed: the forward simulation uses the numpy engine, "
            "about 100 times slower (pip install numba)",
            RuntimeWarning,
            stacklevel=3,
        )
        return "numpy"
    if _forward_kernels.CACHE_PROBLEM is not None:
        # Shown once per process (the default filter): one line from the CLI.
        warnings.warn(
            "no writable cache folder for the compiled kernels: they are compiled in every "
            "process (about 10 s); set NUMBA_CACHE_DIR to a writable folder to keep them",
            SpinestabWarning,
            stacklevel=1,  # one location: shown once whoever asks
        )
    return "numba"


def integrate(
    plant: Plant,
    schedule: Schedule,
    batch: Batch,
    *,
    engine: str | None = None,
    record_muscles: bool = False,
    progress=None,
    threads: int = 1,
    group_weights: np.ndarray | None = None,
) -> Trajectories:
    """RK4 with the delayed reflex for the B runs of ``batch`` (see
    :mod:`spinestab.forward.simulate` for the discretisation).

    Parameters
    ----------
    plant, schedule, batch : the model's constants, the inputs on the fine time grid
        (:func:`schedule`) and the per-run parameters.
    engine : ``"numba"`` (compiled kernel), ``"numpy"`` (the reference) or None
        (:func:`resolve_engine`); the kernel handles any number of muscles (a model of
        more than :data:`spinestab.forward.kernels.MIN_ROW_STRIDE` compiles its own).
    record_muscles : also record the muscle quantities (:attr:`Trajectories.muscles`).
    progress : ``progress(k, K)`` after every step (numpy) or block of steps (numba).
    threads : numba threads to spread the runs over (results do not depend on it); the
        numpy engine integrates the batch in one thread.
    group_weights : (m, G) weights (:meth:`~spinestab.mechanics.model.Model.group_weights`)
        to record the group means of the feedback activation at the samples
        (:attr:`Trajectories.group_feedback`), without the per-muscle records; or None.
    """
    kw = dict(record_muscles=record_muscles, progress=progress, group_weights=group_weights)
    if resolve_engine(engine) == "numba":
        fk = _forward_kernels
        assert fk is not None  # resolve_engine chooses numba only when it imports
        return _integrate_numba(plant, schedule, batch, threads=threads, **kw)
    return _integrate_numpy(plant, schedule, batch, **kw)


def compile_kernels(model: Model, *, parallel: bool = False) -> None:
    """Compile the serial kernel (and, with ``parallel``, the threaded one) for ``model``, or
    load it from numba's cache, with the one signature every run uses, by integrating one
    step of one run at rest; nothing without numba. Only what runs is compiled: a single
    forward run or a one-thread sweep never uses the threaded kernel. A compile started by
    :func:`compile_kernels_in_background` for the same kernels is waited for first (its
    result is then loaded from the cache)."""
    fk = _forward_kernels
    m = model.n_muscles
    if fk is None:
        return
    child = _BACKGROUND.pop(fk.row_stride(m), None)
    if child is not None:
        child.join()
    h = 1e-3
    zeros = np.zeros(3)
    sched = Schedule(
        h=h,
        record_stride=1,
        a_ff=np.zeros((2, m)),
        a_ff_half=np.zeros((1, m)),
        ext_T=np.zeros((2, 3)),
        ext_half_T=np.zeros((1, 3)),
        l_d=np.zeros((2, m)),
        q0=zeros,
        qd0=zeros,
    )
    batch = Batch(
        gain=np.zeros((1, m)),
        activation_per_rate=np.zeros((1, m)),
        delay=np.full((1, m), h),
        continuous=False,
        pert_magnitude=np.zeros(1),
        pert_onset=np.zeros(1),
        pert_duration=np.ones(1),
        pert_direction=np.array([[0.0, 0.0, -1.0]]),
        pert_shape="rectangular",
        pert_frame="body",
    )
    plant = Plant.from_model(model)
    from spinestab.compile_child import collector_paused

    with collector_paused():
        for threads in (1, 2) if parallel else (1,):
            _integrate_numba(plant, sched, batch, record_muscles=True, threads=threads)
    _COMPILED.add(fk.row_stride(m))


#: Children compiling the serial kernel, by row stride (:func:`compile_kernels_in_background`).
_BACKGROUND: dict = {}
#: Row strides whose serial kernel this process has compiled or loaded already.
_COMPILED: set = set()


def compile_kernels_in_background(model: Model) -> bool:
    """Start compiling the serial kernel for ``model`` in a child process
    (:mod:`spinestab.compile_child`), so that the compile (about 8 s of one core) runs
    beside this process's work; the child writes numba's disk cache and
    :func:`compile_kernels` later waits for it and loads the result.

    Returns whether a child was started: not without numba, without a disk cache, for a
    model whose kernels are not cached on disk (more than
    :data:`spinestab.forward.kernels.MIN_ROW_STRIDE` muscles), when one is already running
    for these kernels, or when this process has them already. A warm cache costs the
    child only its start and load (about a second).
    """
    from spinestab.compile_child import child_program, start_child

    fk = _forward_kernels
    if fk is None or fk.CACHE_PROBLEM is not None:
        return False
    stride = fk.row_stride(model.n_muscles)
    if stride != fk.MIN_ROW_STRIDE or stride in _BACKGROUND or stride in _COMPILED:
        return False
    child = start_child(child_program("spinestab.forward.engine", "compile_kernels"), model)
    if child is None:
        return False
    _BACKGROUND[stride] = child
    return True


def compiling_in_background() -> bool:
    """Whether a child of :func:`compile_kernels_in_background` is still at work (its
    callers can then keep other children of theirs from competing with it for the cores)."""
    return any(child.is_alive() for child in _BACKGROUND.values())
