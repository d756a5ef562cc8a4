"""``spinestab export-osim --chain``: the exported lumbar chain against the real OpenSim.

OpenSim's moment arm (``computeMomentArm``) is ``-dL/dq`` for each coordinate, compared with
``-`` the chain's ``dL/dq``; its inverse dynamics reports generalised forces, compared with
the chain's ``E_j^T M_j`` of the per-level moments in the disc frames
(:func:`spinestab.mechanics.chain_dynamics.generalised_moment`).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import spinestab
from spinestab.errors import InputError
from spinestab.io.christophy import load_christophy_chain
from spinestab.io.osim_chain import (
    BODY_NAMES,
    COORDINATE_NAMES,
    chain_osim_bytes,
    write_chain_osim,
)
from spinestab.mechanics import muscle
from spinestab.mechanics.chain import N_CHAIN_DOF, N_LEVELS, mode_matrix
from spinestab.mechanics.chain_dynamics import generalised_moment, level_dynamics
from spinestab.mechanics.chain_kinematics import chain_geometry, chain_pose

osim = pytest.importorskip("opensim")


@pytest.fixture(scope="module")
def chain():
    return load_christophy_chain().model


def _load(path: Path, *, muscles: bool = True, springs: bool = True):
    osim.Logger.removeFileSink()  # OpenSim would write ./opensim.log
    osim.Logger.setLevelString("error")
    om = osim.Model(str(path))
    forces = om.getForceSet()
    for i in range(forces.getSize()):
        f = forces.get(i)
        is_spring = f.getConcreteClassName() == "SpringGeneralizedForce"
        f.set_appliesForce(springs if is_spring else muscles)
    state = om.initSystem()
    return om, state


@pytest.fixture(scope="module")
def exported(chain, tmp_path_factory):
    folder = tmp_path_factory.mktemp("chain_osim")
    independent = write_chain_osim(chain, folder / "chain.osim")
    rhythm = write_chain_osim(chain, folder / "rhythm.osim", mode="rhythm")
    return independent, rhythm


def _set(om, state, q, qd=None) -> None:
    """All 15 coordinates (and rates) at once, no assembly (the joints have no constraints)."""
    rates = np.zeros_like(q) if qd is None else qd
    for name, value, rate in zip(COORDINATE_NAMES, q, rates):
        coord = om.getCoordinateSet().get(name)
        coord.setValue(state, float(value), False)
        coord.setSpeedValue(state, float(rate))
    om.realizeVelocity(state)


def _matrix(R) -> np.ndarray:
    return np.array([[R.get(i, j) for j in range(3)] for i in range(3)])


def _vec3(v) -> np.ndarray:
    return np.array([v.get(i) for i in range(3)])


def test_bodies_joints_and_forces_read_back(chain, exported):
    om, _ = _load(exported[0])
    assert [om.getCoordinateSet().get(i).getName() for i in range(N_CHAIN_DOF)] == list(
        COORDINATE_NAMES
    )
    assert om.getMuscles().getSize() == chain.n_muscles
    assert om.getForceSet().getSize() == chain.n_muscles + N_CHAIN_DOF
    assert om.getConstraintSet().getSize() == 0
    for b, name in enumerate(BODY_NAMES):
        body = om.getBodySet().get(name)
        assert body.getMass() == chain.mass[b]
        # In the body's frame, whose origin is the centre of the level below it.
        com = chain.com_S[b] - chain.joint_centre_S[b]
        np.testing.assert_array_equal(_vec3(body.getMassCenter()), com)
        inertia = body.getInertia()
        moments, products = _vec3(inertia.getMoments()), _vec3(inertia.getProducts())
        I_c = np.diag(moments)
        I_c[0, 1] = I_c[1, 0] = products[0]
        I_c[0, 2] = I_c[2, 0] = products[1]
        I_c[1, 2] = I_c[2, 1] = products[2]
        np.testing.assert_array_equal(I_c, chain.inertia_S[b])
    forces = om.getForceSet()
    for k, c in enumerate(COORDINATE_NAMES):
        spring = osim.SpringGeneralizedForce.safeDownCast(forces.get(f"{c}_disc"))
        assert spring.getStiffness() == chain.passive_stiffness.reshape(-1)[k]
        assert spring.getRestLength() == 0.0 and spring.getViscosity() == 0.0
    for i in range(0, chain.n_muscles, 17):
        mus = osim.RigidTendonMuscle.safeDownCast(om.getMuscles().get(chain.names[i]))
        assert mus.getMaxIsometricForce() == chain.f_max[i]
        assert mus.getOptimalFiberLength() == chain.optimal_length[i]
        n_points = chain.path_start[i + 1] - chain.path_start[i]
        assert mus.getGeometryPath().getPathPointSet().getSize() == n_points
    groups = {forces.getGroup(i).getName() for i in range(forces.getNumGroups())}
    assert groups == set(chain.groups)


def test_bodies_move_as_the_chains_forward_kinematics(chain, exported):
    om, state = _load(exported[0])
    rng = np.random.default_rng(3)
    for _ in range(3):
        q = rng.normal(0.0, 0.2, N_CHAIN_DOF)
        _set(om, state, q)
        pose = chain_pose(chain, q)
        for b, name in enumerate(BODY_NAMES):
            X = om.getBodySet().get(name).getTransformInGround(state)
            np.testing.assert_allclose(_matrix(X.R()), pose.R[0, b + 1], rtol=0, atol=1e-14)
            np.testing.assert_allclose(_vec3(X.p()), pose.centre_S[0, b], rtol=0, atol=1e-14)


def test_every_path_length_and_moment_arm_equals_the_chains(chain, exported):
    om, state = _load(exported[0])
    muscles = om.getMuscles()
    coords = [om.getCoordinateSet().get(c) for c in COORDINATE_NAMES]
    rng = np.random.default_rng(29)
    worst_length = worst_arm = 0.0
    largest_arm = 0.0
    for _ in range(2):
        q = rng.normal(0.0, 0.15, N_CHAIN_DOF)  # independent levels, 3-D at every level
        _set(om, state, q)
        g = chain_geometry(chain, q)
        for i, name in enumerate(chain.names):
            mus = muscles.get(name)
            worst_length = max(worst_length, abs(mus.getLength(state) - g.length[0, i]))
            for k, c in enumerate(coords):
                arm = mus.computeMomentArm(state, c)  # -dL/dq
                worst_arm = max(worst_arm, abs(-arm - g.moment_arm[0, i, k]))
        largest_arm = max(largest_arm, float(np.abs(g.moment_arm).max()))
        # The normalised fibre length is the chain's L / l_opt (rigid tendon of length 0).
        i = chain.names.index("LTpL_L5_r")
        norm = osim.RigidTendonMuscle.safeDownCast(muscles.get(chain.names[i]))
        assert norm.getNormalizedFiberLength(state) == pytest.approx(
            g.length[0, i] / chain.optimal_length[i], rel=1e-12
        )
    # spinestab's curves, tabulated as the single-joint export tabulates them (1e-3).
    om.realizeDynamics(state)
    L = g.length[0]
    f_l, _ = muscle.force_length(L / chain.optimal_length, chain.params)
    f_p, _ = muscle.passive_force(
        (L - chain.passive_slack_length) / chain.optimal_length, chain.params
    )
    got = np.array(
        [
            [
                muscles.get(n).getActiveForceLengthMultiplier(state),
                muscles.get(n).getPassiveForceMultiplier(state),
            ]
            for n in chain.names
        ]
    )
    assert f_p.max() > 0.05 and f_l.min() < 0.9
    np.testing.assert_allclose(got[:, 0], f_l, rtol=0, atol=1e-3)
    # The passive table ends at twice f_max (OpenSim extrapolates linearly beyond it).
    within = f_p < 2.0
    np.testing.assert_allclose(got[within, 1], f_p[within], rtol=0, atol=1e-3)
    assert largest_arm > 0.05  # real moment arms, not zeros
    assert worst_length < 1e-9 and worst_arm < 1e-9, (worst_length, worst_arm)


def _motion(n_frames: int, seed: int):
    """A smooth 15-DOF motion: every level angle ``A sin(w t + phi)``, with its rates."""
    rng = np.random.default_rng(seed)
    amp = rng.uniform(0.05, 0.25, N_CHAIN_DOF)
    w = 2.0 * np.pi * rng.uniform(0.5, 2.0, N_CHAIN_DOF)
    phase = rng.uniform(0.0, 2.0 * np.pi, N_CHAIN_DOF)
    t = np.linspace(0.0, 1.0, n_frames)[:, None]
    arg = w * t + phase
    return amp * np.sin(arg), amp * w * np.cos(arg), -amp * w**2 * np.sin(arg)


@pytest.mark.parametrize("springs", [True, False])
def test_inverse_dynamics_equals_the_chains_generalised_moments(chain, exported, springs):
    om, state = _load(exported[0], muscles=False, springs=springs)
    q, qd, qdd = _motion(12, seed=5)
    dyn = level_dynamics(chain, q, qd, qdd)
    # OpenSim's residual: what the joint actuators must supply, every applied force included.
    moment = dyn.required_muscle if springs else dyn.inertial - dyn.gravity
    expected = generalised_moment(dyn.pose, moment)
    solver = osim.InverseDynamicsSolver(om)
    got = np.empty_like(expected)
    for k in range(q.shape[0]):
        _set(om, state, q[k], qd[k])
        udot = osim.Vector(N_CHAIN_DOF, 0.0)
        for j in range(N_CHAIN_DOF):
            udot.set(j, float(qdd[k, j]))
        tau = solver.solve(state, udot)
        got[k] = [tau.get(j) for j in range(N_CHAIN_DOF)]
    scale = np.abs(expected).max()
    assert scale > 20.0  # a real load: the weight of the moving torso
    rel = np.abs(got - expected).max() / scale
    assert rel < 1e-8, rel
    # The springs' share is -K q exactly: the two exports differ by K q.
    passive = generalised_moment(dyn.pose, dyn.passive)
    np.testing.assert_allclose(passive, -q * chain.passive_stiffness.reshape(-1), rtol=1e-12)


def test_the_rhythm_couplers_give_the_rhythms_dependent_coordinates(chain, exported):
    om, state = _load(exported[1])
    assert om.getConstraintSet().getSize() == 3 * (N_LEVELS - 1)
    om.set_assembly_accuracy(1e-12)
    state = om.initSystem()
    coords = om.getCoordinateSet()
    C = mode_matrix(chain, "rhythm")
    worst = 0.0
    for r in np.radians([[-40.0, 10.0, 8.0], [25.0, -15.0, -20.0]]):
        q = C @ r
        for k in range(3):  # the L5-S1 coordinates drive the couplers
            coords.get(COORDINATE_NAMES[k]).setValue(state, float(q[k]), False)
            coords.get(COORDINATE_NAMES[k]).setLocked(state, True)
        om.assemble(state)
        got = np.array([coords.get(c).getValue(state) for c in COORDINATE_NAMES])
        for k in range(3):
            coords.get(COORDINATE_NAMES[k]).setLocked(state, False)
        worst = max(worst, float(np.abs(got - q).max()))
        om.realizePosition(state)
        g = chain_geometry(chain, q)
        lengths = np.array([om.getMuscles().get(n).getLength(state) for n in chain.names])
        np.testing.assert_allclose(lengths, g.length[0], rtol=0, atol=1e-10)
    assert worst < 1e-10, worst


def test_a_rhythm_without_an_l5s1_share_is_refused(chain):
    shares = chain.rhythm.copy()
    shares[:, 1] = [0.0, 0.25, 0.25, 0.25, 0.25]
    with pytest.raises(InputError, match="L5-S1 share of bending"):
        chain_osim_bytes(chain.replace(rhythm=shares), mode="rhythm")
    with pytest.raises(InputError, match="allowed: independent, rhythm, l5s1"):
        chain_osim_bytes(chain, mode="trunk")


def test_the_l5s1_export_locks_every_level_above_l5s1(chain, tmp_path):
    """Mode ``l5s1``: the twelve coordinates above L5-S1 locked at 0, so that the file moves
    as the chain's single-joint limit ``q = C r``: path lengths and the L5-S1 moment arms
    equal the chain's after OpenSim assembles the pose."""
    om, state = _load(write_chain_osim(chain, tmp_path / "l5s1.osim", mode="l5s1"))
    coords = om.getCoordinateSet()
    locked = [coords.get(c).getLocked(state) for c in COORDINATE_NAMES]
    assert locked == [False] * 3 + [True] * 12
    C = mode_matrix(chain, "l5s1")
    muscles = om.getMuscles()
    worst_length = worst_arm = 0.0
    for r in np.radians([[-40.0, 10.0, 8.0], [25.0, -15.0, -20.0]]):
        for k in range(3):
            coords.get(COORDINATE_NAMES[k]).setValue(state, float(r[k]), False)
        om.assemble(state)
        got = np.array([coords.get(c).getValue(state) for c in COORDINATE_NAMES])
        q = C @ r
        np.testing.assert_array_equal(got, q)  # the locked levels stay at 0
        om.realizePosition(state)
        g = chain_geometry(chain, q)
        for i, name in enumerate(chain.names):
            mus = muscles.get(name)
            worst_length = max(worst_length, abs(mus.getLength(state) - g.length[0, i]))
            for k in range(3):
                arm = mus.computeMomentArm(state, coords.get(COORDINATE_NAMES[k]))
                worst_arm = max(worst_arm, abs(-arm - g.moment_arm[0, i, k]))
    print(f"l5s1 export: lengths {worst_length:.2g} m, L5-S1 moment arms {worst_arm:.2g} m")
    assert worst_length < 1e-9 and worst_arm < 1e-9, (worst_length, worst_arm)
    # The independent export is the same file but for the locks (and the mode's name).
    mode_l5s1 = chain_osim_bytes(chain, mode="l5s1", name="same")
    assert mode_l5s1.count(b"<locked>true</locked>") == 12
    unlocked = mode_l5s1.replace(b"<locked>true</locked>", b"<locked>false</locked>")
    assert unlocked.replace(b"l5s1 levels", b"independent levels") == chain_osim_bytes(
        chain, name="same"
    )


def _cli(*args: str) -> subprocess.CompletedProcess:
    src = str(Path(spinestab.__file__).resolve().parents[1])
    env = {**os.environ, "PYTHONPATH": src + os.pathsep + os.environ.get("PYTHONPATH", "")}
    return subprocess.run(
        [sys.executable, "-m", "spinestab.cli", "export-osim", *args],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )


def test_export_command_writes_a_loadable_chain_and_refuses_to_overwrite(tmp_path):
    out = tmp_path / "chain.osim"
    proc = _cli("--chain", "--chain-mode", "rhythm", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "wrote" in proc.stdout
    om, _ = _load(out)
    assert om.getNumCoordinates() == N_CHAIN_DOF and om.getConstraintSet().getSize() == 12
    before = out.read_bytes()
    proc = _cli("--chain", "--out", str(out))
    assert proc.returncode == 2 and "exists" in proc.stderr
    assert out.read_bytes() == before
    proc = _cli("--chain-mode", "rhythm", "--out", str(tmp_path / "other.osim"))
    assert proc.returncode == 2 and "only with --chain" in proc.stderr
    proc = _cli("--chain", "--overwrite", "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    assert _load(out)[0].getConstraintSet().getSize() == 0
    assert [p.name for p in tmp_path.iterdir()] == ["chain.osim"]  # no temporary left


def test_export_of_a_chain_scenario_takes_its_mode_and_muscle_constants(tmp_path):
    """``--scenario`` with a [chain] scenario exports that scenario's chain in its mode."""
    from spinestab import cli
    from spinestab.scenario.chain import build_chain_task, load_chain_scenario

    s = tmp_path / "s.toml"
    s.write_text(
        '[chain]\nmode = "rhythm"\n[muscle]\nspecific_tension_MPa = 0.4\n'
        '[motion]\ntype = "point_to_point"\ntarget_deg = { flexion = 10.0 }\nduration_s = 1.0\n'
    )
    out = tmp_path / "s.osim"
    assert cli.main(["export-osim", "--scenario", str(s), "--out", str(out)]) == 0
    om, _ = _load(out)
    assert om.getConstraintSet().getSize() == 12  # the scenario's rhythm couplers
    chain = build_chain_task(load_chain_scenario(s)).model
    f_max = [om.getMuscles().get(n).getMaxIsometricForce() for n in chain.names]
    assert np.allclose(f_max, chain.f_max, rtol=1e-15, atol=0.0)
    assert not np.allclose(chain.f_max, load_christophy_chain().model.f_max)
    # The mode given on the command line wins over the scenario's.
    out2 = tmp_path / "i.osim"
    argv = ["export-osim", "--scenario", str(s), "--chain-mode", "independent", "--out", str(out2)]
    assert cli.main(argv) == 0
    assert _load(out2)[0].getConstraintSet().getSize() == 0


def test_a_chain_with_nonlinear_discs_is_not_exported_as_linear(tmp_path):
    chain = load_christophy_chain(passive="nonlinear").model
    with pytest.raises(InputError, match="nonlinear disc curves"):
        write_chain_osim(chain, tmp_path / "x.osim")
    assert not (tmp_path / "x.osim").exists()
