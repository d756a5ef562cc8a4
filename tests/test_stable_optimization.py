"""Stability-constrained static optimisation on the bundled model (paper Case 1 with stability)."""

from __future__ import annotations

import numpy as np
import pytest

import spinestab as ss
from spinestab.mechanics.stability import StiffnessModel
from spinestab.optimize.static import StabilityConstraint, stable_static_optimization
from spinestab.status import Status

RATE_HZ = 50.0  # coarse sampling keeps the test fast; each frame is independent
MARGIN = 1.0  # [N·m/rad]
#: The solver's barrier keeps the LMI strictly feasible; allow its stopping tolerance.
LMI_TOL = 1e-6
#: Moment-equation residual of the LMI solver at tol = 1e-7 [N·m].
MOMENT_TOL = 1e-6


@pytest.fixture(scope="module")
def bergmark10():
    model = ss.load_model()
    task = ss.point_to_point(
        [0, 0, 0], ss.from_clinical_deg([60, 0, 0]), duration=1.0, rate_hz=RATE_HZ
    )
    constraint = StabilityConstraint(
        margin=MARGIN, stiffness=StiffnessModel.paper("bergmark", q=10.0)
    )
    return model, stable_static_optimization(model, task, constraint=constraint)


def test_every_frame_certified_and_constraint_met(bergmark10):
    _, r = bergmark10
    sol = r.stable.solution
    assert np.all(sol.status == Status.OPTIMAL)
    assert np.all(r.stable_stability.energy_min_eigenvalue >= MARGIN - LMI_TOL)
    assert np.all(np.abs(sol.duality_gap) <= 1e-5 * np.maximum(1.0, sol.objective))
    assert np.abs(r.stable.muscle_moment - r.stable.frames.required_moment_T).max() < MOMENT_TOL


def test_the_constrained_solution_reports_its_frames(bergmark10):
    _, r = bergmark10
    assert r.stable.report().startswith(f"all {r.status.size} frames optimal")


def test_constraint_costs_activation_only_where_plain_solution_is_unstable(bergmark10):
    _, r = bergmark10
    plain_ok = r.plain_stability.energy_min_eigenvalue >= MARGIN
    cost_plain = np.sum(r.plain.activation**2, axis=1)
    cost_stable = np.sum(r.stable.activation**2, axis=1)
    assert np.all(cost_stable >= cost_plain - 1e-7)
    np.testing.assert_allclose(
        r.stable.activation[plain_ok], r.plain.activation[plain_ok], atol=1e-5
    )
    assert np.all(cost_stable[~plain_ok] > cost_plain[~plain_ok])
    # Near upright the plain solution is unstable (gravity beats the small muscle forces).
    assert not plain_ok[0]


def test_frames_the_constraint_leaves_alone_keep_the_plain_optimum_exactly(bergmark10):
    """Where the LMI is inactive (zero multiplier) and the plain optimum meets it, the result
    is that optimum itself: no co-activation at all, and the same linearisation."""
    _, r = bergmark10
    Z = r.stable.solution.multipliers.stiffness
    inactive = ~np.any(Z != 0.0, axis=(1, 2))
    assert 0 < inactive.sum() < inactive.size
    assert np.all(r.coactivation[inactive] == 0.0)
    assert np.all(np.any(r.coactivation[~inactive] != 0.0, axis=1))
    for name in ("eigenvalues", "energy_min_eigenvalue", "damping_min_eigenvalue"):
        got, plain = getattr(r.stable_stability, name), getattr(r.plain_stability, name)
        np.testing.assert_array_equal(got[inactive], plain[inactive], err_msg=name)


def test_coactivation_is_antagonist_extensor_activity_early_in_flexion(bergmark10):
    """Paper §III: the constraint raises LT and IL activity in the first phase."""
    model, r = bergmark10
    groups = np.array(model.muscles.groups)
    early = r.plain.motion.time < 0.3
    extensors = np.isin(groups, ["LT", "IL"])
    assert r.coactivation[early][:, extensors].max() > 0.01


def test_sagittal_frames_stable_by_eigenvalues_once_energy_criterion_holds(bergmark10):
    """On the paper task the energy-LMI solution with damping also meets max Re eig(A) < 0."""
    _, r = bergmark10
    lin = r.stable_stability
    damped = lin.damping_min_eigenvalue > 1e-3
    assert np.all(lin.max_real[damped] < 0)


@pytest.fixture(scope="module")
def coarse_task():
    return ss.load_model(), ss.point_to_point(
        [0, 0, 0], ss.from_clinical_deg([60, 0, 0]), duration=1.0, rate_hz=20.0
    )


#: Objective tolerance against SLSQP: its ftol 1e-10 and our duality gap ~1e-7.
OBJECTIVE_TOL = 1e-6


def test_eigenvalue_criterion_at_least_as_good_as_slsqp_with_eigenvalue_constraint(coarse_task):
    """The generic competitor: SLSQP on max Re eig(A(a)) <= -delta from the least-norm start."""
    from spinestab.optimize.slsqp import solve_eigenvalue_slsqp

    model, task = coarse_task
    constraint = StabilityConstraint(
        criterion="eigenvalue",
        margin=0.0,
        refine=True,
        stiffness=StiffnessModel.paper("bergmark", 10.0),
    )
    r = stable_static_optimization(model, task, constraint=constraint)
    assert r.feasible, r.report()
    delta = constraint.eigenvalue_strictness
    # Ours meets the strict criterion everywhere (LMI point or refined point).
    assert np.all(r.stable_stability.max_real <= -min(delta, 1e-4))
    body = stability_terms(model, r, constraint)
    M0, M = body
    P = r.plain.problems
    ref = solve_eigenvalue_slsqp(
        P.A_eq, P.b_eq, M0, M, criterion="spectral_abscissa", threshold=delta, chain=True
    )
    ours = np.sum(r.stable.activation**2, axis=1)
    theirs = np.sum(ref.a**2, axis=1)
    ok = np.asarray(ref.feasible, dtype=bool)
    assert ok.sum() >= ok.size // 2
    assert np.all(ours[ok] <= theirs[ok] + OBJECTIVE_TOL * np.maximum(1.0, theirs[ok]))


def stability_terms(model, r, constraint):
    from spinestab.mechanics import stability

    body = stability.affine_terms(model, r.plain.frames, constraint.stiffness)
    return stability.state_matrix_terms(body, model.body.inertia_T)


def test_energy_criterion_not_worse_than_slsqp_on_the_same_lmi(coarse_task):
    from spinestab.mechanics import stability
    from spinestab.optimize.slsqp import solve_eigenvalue_slsqp

    model, task = coarse_task
    constraint = StabilityConstraint(margin=5.0, stiffness=StiffnessModel(kind="bergmark", q=6.0))
    r = stable_static_optimization(model, task, constraint=constraint)
    assert r.feasible, r.report()
    energy = stability.energy_terms(model, r.plain.frames, constraint.stiffness)
    sym = lambda X: 0.5 * (X + np.swapaxes(X, -1, -2))  # noqa: E731
    P = r.plain.problems
    ref = solve_eigenvalue_slsqp(
        P.A_eq,
        P.b_eq,
        sym(energy.H0),
        sym(energy.H),
        criterion="min_eigenvalue",
        threshold=constraint.margin,
    )
    ours = np.sum(r.stable.activation**2, axis=1)
    ok = np.asarray(ref.feasible, dtype=bool)
    assert np.all(ours[ok] <= np.sum(ref.a[ok] ** 2, axis=1) + OBJECTIVE_TOL)
    assert np.all(r.stable_stability.energy_min_eigenvalue >= constraint.margin - LMI_TOL)


def test_curve_stiffness_cannot_stabilise_upright_and_says_so(coarse_task):
    """NOTES §2: with Thelen curves active stiffness vanishes at optimal length."""
    model, task = coarse_task
    r = stable_static_optimization(model, task, constraint=StabilityConstraint(margin=1.0))
    assert r.status[0] == Status.INFEASIBLE
    assert r.best_margin[0] < 1.0
    assert not r.feasible
    assert "best reachable stiffness margin" in r.report()
    # The constrained solution (an LMI result behind it) reports its frames as a plain one.
    assert "frame 0 (t = 0 s): INFEASIBLE; missing moment: none" in r.stable.report()


@pytest.mark.parametrize("q", [1e-16, 1e-300])
def test_a_vanishing_bergmark_stiffness_is_reported_per_frame(coarse_task, q):
    """q -> 0: no co-activation stabilises the upright trunk, and every frame says so with
    its best margin (the best-margin search's start lost its offset in the rounding of the
    smallest eigenvalue and the solver crashed unpacking None)."""
    model, task = coarse_task
    constraint = StabilityConstraint(
        criterion="eigenvalue", margin=0.0, stiffness=StiffnessModel.paper("bergmark", q)
    )
    r = stable_static_optimization(model, task, constraint=constraint)
    assert not r.feasible and np.all(r.status != Status.OPTIMAL)
    assert "frame 0 (t = 0 s)" in r.report()


def paper_pipeline(q, rate_hz):
    """The paper's task with the eigenvalue criterion on Bergmark ``q`` at ``rate_hz``, and the
    LMI inputs the pipeline built, to solve frames on their own."""
    from spinestab.mechanics import stability
    from spinestab.optimize.lmi import solve_lmi_qp

    model = ss.load_model()
    task = ss.point_to_point(
        [0, 0, 0], ss.from_clinical_deg([60, 0, 0]), duration=1.0, rate_hz=rate_hz
    )
    constraint = StabilityConstraint(
        criterion="eigenvalue", margin=0.0, stiffness=StiffnessModel.paper("bergmark", q)
    )
    r = stable_static_optimization(model, task, constraint=constraint)
    terms = stability.affine_terms(model, r.plain.frames, constraint.stiffness)
    q_terms = terms.q_form()
    energy = stability.energy_terms(model, r.plain.frames, constraint.stiffness, q_terms=q_terms)

    def alone(rows, **options):
        """The LMI solve of ``rows`` on their own (no chaining), as the pipeline asks
        (``options`` replace or add keyword arguments)."""
        kwargs = dict(
            margin=constraint.lmi_margin,
            T0=np.zeros((rows.size, 3, 3)),
            T=q_terms.V[rows],
            damping_margin=constraint.damping_margin,
            tol=1e-7,
            equality_multipliers=r.plain.solution.multipliers[rows],
        )
        kwargs.update(options)
        P = r.plain.problems
        return solve_lmi_qp(P.A_eq[rows], P.b_eq[rows], energy.H0[rows], energy.H[rows], **kwargs)

    # The LMIs' scales in the solver's guarantee: lmi_min_eigenvalue >= margin - tol max_i
    # ||S_i||_F per frame (likewise for the damping LMI).
    scale = np.stack(
        [np.sqrt(np.sum(S**2, axis=(2, 3))).max(axis=1) for S in (energy.H, q_terms.V)], axis=1
    )
    return constraint, r, alone, scale


@pytest.fixture(scope="module")
def eigenvalue_1khz():
    """The paper's task at 1 kHz with the eigenvalue criterion (what the benchmark times)."""
    return paper_pipeline(10.0, 1000.0)


@pytest.fixture(scope="module")
def eigenvalue_q2_1khz():
    """The softest q of Table II at 1 kHz."""
    return paper_pipeline(2.0, 1000.0)


@pytest.fixture(scope="module")
def eigenvalue_q2_100hz():
    """The softest q of Table II at 100 Hz (the q study's sampling): the LMI binds on most
    frames, and a solved neighbour can be eight frames (80 ms) away."""
    return paper_pipeline(2.0, 100.0)


def assert_certified(res, rows, constraint, scale):
    """OPTIMAL with the certificate :func:`solve_lmi_qp` promises at tol = 1e-7 (``scale``:
    the LMIs' scales of the frames ``rows``)."""
    tol = 1e-7
    assert np.all(res.status[rows] == Status.OPTIMAL)
    assert np.all(np.abs(res.duality_gap[rows]) <= tol * (1 + res.objective[rows]))
    lmi, damping = res.lmi_min_eigenvalue[rows], res.damping_min_eigenvalue[rows]
    assert np.all(lmi >= constraint.lmi_margin - tol * scale[:, 0])
    assert np.all(damping >= constraint.damping_margin - tol * scale[:, 1])


def binding(sol):
    """Frames where the stiffness LMI binds alone, and where both LMIs bind."""
    Z = sol.multipliers
    stiff = np.any(Z.stiffness != 0.0, axis=(1, 2))
    damp = np.any(Z.damping != 0.0, axis=(1, 2))
    return np.flatnonzero(stiff & ~damp), np.flatnonzero(stiff & damp)


def test_frames_where_one_lmi_binds_are_polished_from_a_solved_neighbour(eigenvalue_1khz):
    """Consecutive frames where the stiffness LMI binds alone: all but every 16th go to the
    rank-one polish straight from the nearest of those (no barrier step), and most are
    finished by it. Each frame's certificate holds, and the optimum is the frame's own
    (solved alone: within what the two duality gaps allow, Σa² being 1-strongly convex)."""
    from spinestab.optimize.lmi_polish import POLISH_STEPS

    constraint, r, alone, scale = eigenvalue_1khz
    sol = r.stable.solution
    one, _ = binding(sol)
    assert one.size > 300  # the case this test is about
    ref = alone(one)
    assert_certified(sol, one, constraint, scale[one])
    assert_certified(ref, np.arange(one.size), constraint, scale[one])
    polish_only = sol.iterations[one] == POLISH_STEPS
    assert np.count_nonzero(polish_only) > 0.6 * one.size
    assert not np.any(ref.iterations == POLISH_STEPS)  # alone, each frame takes the barrier
    bound = np.sqrt(np.abs(sol.duality_gap[one])) + np.sqrt(np.abs(ref.duality_gap)) + 1e-12
    assert np.all(np.abs(sol.a[one] - ref.a).max(axis=1) <= bound)


def test_frames_where_both_lmis_bind_start_from_a_solved_neighbour(eigenvalue_1khz):
    """At the odd frame where the stiffness and the damping LMIs both bind, the solve of
    the consecutive frames starts from the nearest frame solved before it. It must reach the
    same certificate as the frame solved on its own from the cold start, in fewer Newton
    steps, and the same optimum within what the two duality gaps allow."""
    constraint, r, alone, scale = eigenvalue_1khz
    sol = r.stable.solution
    one, both = binding(sol)
    assert both.size >= 1 and one.size > 100  # the case this test is about
    ref = alone(both)
    assert_certified(sol, both, constraint, scale[both])
    assert_certified(ref, np.arange(both.size), constraint, scale[both])
    assert np.all(sol.iterations[both] < ref.iterations)
    bound = np.sqrt(np.abs(sol.duality_gap[both])) + np.sqrt(np.abs(ref.duality_gap))
    assert np.all(np.abs(sol.a[both] - ref.a).max(axis=1) <= bound)


@pytest.mark.parametrize(
    ("pipeline", "rows"),
    [("eigenvalue_q2_1khz", [810, 826, 827]), ("eigenvalue_q2_100hz", [79])],
)
def test_frames_whose_neighbours_are_a_poor_start_end_as_from_the_cold_start(
    request, pipeline, rows
):
    """At q = 2 the LMI binds on most frames and a neighbour's optimum can be a poor start.
    At 1 kHz the barrier from it stalls next to the boundary of the cone on three frames
    (they ended INFEASIBLE, after a max-margin search that did not finish either); at
    100 Hz the neighbours, 80 ms apart, finish few frames by the polish (frame 79 ended
    INFEASIBLE the same way). Every frame must end as it does from its own cold start:
    OPTIMAL with its certificate, within what the two duality gaps allow of the frame
    solved alone."""
    constraint, r, alone, scale = request.getfixturevalue(pipeline)
    sol = r.stable.solution
    assert_certified(sol, np.arange(r.status.size), constraint, scale)
    assert np.all(r.status == Status.OPTIMAL)
    assert np.all(r.stable_stability.max_real < 0.0)
    rows = np.array(rows)
    ref = alone(rows)
    assert_certified(ref, np.arange(rows.size), constraint, scale[rows])
    bound = np.sqrt(np.abs(sol.duality_gap[rows])) + np.sqrt(np.abs(ref.duality_gap))
    assert np.all(np.abs(sol.a[rows] - ref.a).max(axis=1) <= bound)


def test_a_best_margin_search_that_did_not_finish_certifies_nothing(eigenvalue_q2_100hz):
    """A frame the solver does not finish (frame 79, which is feasible: it is solved above;
    here with a limit of two Newton steps and no multipliers to start from, so that not even
    the plain QP converges) goes to the max-margin SDP. From the box centre (no QP solution
    to start from) that search stops at its own iteration limit with a margin below the
    requirement. Such a margin is only a lower bound on the best one: the frame is
    NOT_CONVERGED, not INFEASIBLE, and the bound is reported."""
    constraint, r, alone, _ = eigenvalue_q2_100hz
    res = alone(np.array([79]), max_iter=2, equality_multipliers=None)
    assert res.status[0] == Status.NOT_CONVERGED
    assert res.best_margin[0] < constraint.lmi_margin  # a lower bound, below the requirement
    assert r.status[79] == Status.OPTIMAL  # the frame is feasible


def test_best_margins_of_infeasible_frames_are_the_max_margin_sdp_optimum():
    """Curve stiffness (the default) at 100 Hz: 88 frames INFEASIBLE, each with its best
    margin max{t : sym H(a) ⪰ t I, A a = b, 0 <= a <= 1}. Near the end of the flexion
    (0.74-0.87 s) the max-margin search from the box centre stopped at its iteration limit,
    up to 28 N·m/rad below the optimum; from the plain QP's solution it converges. Every
    best margin of those frames and of a few others equals Clarabel's."""
    import cvxpy as cp

    from spinestab.mechanics import stability

    model = ss.load_model()
    task = ss.point_to_point(
        [0, 0, 0], ss.from_clinical_deg([60, 0, 0]), duration=1.0, rate_hz=100.0
    )
    constraint = StabilityConstraint()
    r = stable_static_optimization(model, task, constraint=constraint)
    assert np.count_nonzero(r.status == Status.INFEASIBLE) == 88
    energy = stability.energy_terms(model, r.plain.frames, constraint.stiffness)
    P = r.plain.problems
    for f in [0, 30, 60, *range(74, 88)]:
        assert r.status[f] == Status.INFEASIBLE
        a, t = cp.Variable(model.n_muscles), cp.Variable()
        H = energy.H0[f] + sum(a[i] * energy.H[f, i] for i in range(model.n_muscles))
        problem = cp.Problem(
            cp.Maximize(t),
            [P.A_eq[f] @ a == P.b_eq[f], a >= 0, a <= 1, 0.5 * (H + H.T) >> t * np.eye(3)],
        )
        problem.solve(solver=cp.CLARABEL)
        # The margin the returned activations reach: below the optimum by at most the
        # search's tolerance (1e-7 of the LMI's scale max_i ||H_i||_F), never above it
        # (beyond Clarabel's own accuracy).
        scale = np.sqrt(np.sum(energy.H[f] ** 2, axis=(1, 2))).max()
        assert problem.value - 1e-7 * scale <= r.best_margin[f] <= problem.value + 1e-7


def test_frames_whose_moment_is_just_out_of_reach_are_equality_infeasible():
    """30° of axial rotation in 1 s (100 Hz, Bergmark q = 10, energy margin 5 N·m/rad): from
    0.85 s the required moment is beyond what the muscles can produce. Every frame the plain
    QP certifies INFEASIBLE (Farkas) is EQUALITY_INFEASIBLE for the constrained problem,
    including the first, where the moment lies just outside the achievable set: there the
    dual value of the QP phase grew too slowly to prove it and the frame ended
    NOT_CONVERGED after its iteration limit."""
    model = ss.load_model()
    task = ss.point_to_point(
        [0, 0, 0], ss.from_clinical_deg([0, 0, 30]), duration=1.0, rate_hz=100.0
    )
    constraint = StabilityConstraint(margin=5.0, stiffness=StiffnessModel.paper("bergmark", 10.0))
    r = stable_static_optimization(model, task, constraint=constraint)
    out_of_reach = r.plain.solution.status == Status.INFEASIBLE
    assert np.count_nonzero(out_of_reach) == 16
    np.testing.assert_array_equal(r.status == Status.EQUALITY_INFEASIBLE, out_of_reach)
    assert np.all(r.status[~out_of_reach] == Status.OPTIMAL)


def test_frames_with_a_thin_stable_set_are_solved_to_their_certificate():
    """A combined movement (40° flexion, 20° lateral bending, 15° axial rotation in 1 s,
    100 Hz) on the softest stiffness (q = 2) with a margin of 5 N·m/rad: on the frames
    where the largest reachable margin is only a little above 5 the dual barrier needs more
    than 200 Newton steps (11 frames ended NOT_CONVERGED, their activations violating the
    LMI). Every frame is now OPTIMAL with the documented certificate or certified
    INFEASIBLE, and the optima of the frames that took more than 200 steps are Clarabel's."""
    import cvxpy as cp

    from spinestab.mechanics import stability

    model = ss.load_model()
    task = ss.point_to_point(
        [0, 0, 0], ss.from_clinical_deg([40, 20, 15]), duration=1.0, rate_hz=100.0
    )
    constraint = StabilityConstraint(margin=5.0, stiffness=StiffnessModel.paper("bergmark", 2.0))
    r = stable_static_optimization(model, task, constraint=constraint)
    sol = r.stable.solution
    assert set(np.unique(r.status)) <= {Status.OPTIMAL, Status.INFEASIBLE}
    energy = stability.energy_terms(model, r.plain.frames, constraint.stiffness)
    scale = np.sqrt(np.sum(energy.H**2, axis=(2, 3))).max(axis=1)
    ok = r.status == Status.OPTIMAL
    assert np.all(np.abs(sol.duality_gap[ok]) <= 1e-7 * (1 + sol.objective[ok]))
    assert np.all(sol.lmi_min_eigenvalue[ok] >= 5.0 - 1e-7 * scale[ok])
    long = np.flatnonzero(ok & (sol.iterations > 200))
    assert long.size >= 5  # the case this test is about
    P = r.plain.problems
    m = model.n_muscles
    for f in long[:6]:
        a = cp.Variable(m)
        H = energy.H0[f] + sum(a[i] * energy.H[f, i] for i in range(m))
        problem = cp.Problem(
            cp.Minimize(cp.sum_squares(a)),
            [P.A_eq[f] @ a == P.b_eq[f], a >= 0, a <= 1, 0.5 * (H + H.T) >> 5.0 * np.eye(3)],
        )
        problem.solve(solver=cp.CLARABEL)
        assert abs(sol.objective[f] - problem.value) <= 1e-6 * (1 + problem.value)
