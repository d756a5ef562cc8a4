"""Scenarios and result folders of the multi-level lumbar chain (``[chain]`` scenarios)."""

from __future__ import annotations

import csv
import importlib.util
import json
import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from spinestab import cli
from spinestab.analysis.chain_eigenvalue import chain_eigenvalue_optimization
from spinestab.analysis.chain_loop import chain_reflex_gains
from spinestab.analysis.chain_motion import chain_motion_loop
from spinestab.io import christophy
from spinestab.io.bundled import bundled_path
from spinestab.io.christophy import load_christophy_chain
from spinestab.mechanics.chain import LEVEL_KEYS, LEVELS, mode_matrix
from spinestab.mechanics.chain_stability import (
    chain_matrices,
    chain_stiffness,
    length_hessian,
    tension_hessian,
)
from spinestab.optimize.chain_stability import minimum_stabilising_coactivation
from spinestab.optimize.chain_static import chain_static_optimization
from spinestab.scenario.chain import (
    build_chain_task,
    is_chain_scenario,
    load_chain_scenario,
    parse_chain_scenario,
)
from spinestab.scenario.document import bundled_scenarios, scenario_to_toml
from spinestab.status import Status
from spinestab.study.chain_run import floor_curve, run_chain_scenario

SMALL = """
name = "small-chain"
[chain]
mode = "{mode}"
[motion]
type = "point_to_point"
target_deg = {{ flexion = 30.0 }}
duration_s = 0.5
rate_hz = 40.0
"""


def _run(capsys, *argv) -> tuple[int, str, str]:
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def _rows(path: Path) -> list[dict]:
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def _write(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


@pytest.fixture(scope="module")
def chain():
    return load_christophy_chain().model


# --------------------------------------------------------------------------- physics


def test_tension_hessian_equals_the_per_fascicle_sum(chain):
    """The per-point gathering of the curvature term against sum_i F_i d2L_i/dq2, at random
    postures beyond one frame chunk and random tensions."""
    rng = np.random.default_rng(7)
    q = rng.normal(0.0, 0.08, (70, 15))
    force = rng.uniform(0.0, 400.0, (70, chain.n_muscles))
    ref = np.einsum("nm,nmpq->npq", force, length_hessian(chain, q))
    new = tension_hessian(chain, q, force)
    assert np.abs(new - ref).max() <= 1e-12 * np.abs(ref).max()
    assert np.allclose(new, np.swapaxes(new, 1, 2), rtol=0.0, atol=1e-12 * np.abs(ref).max())


# --------------------------------------------------------------------------- scenarios


def test_bundled_chain_scenarios_load_and_round_trip():
    names = [n for n in bundled_scenarios() if is_chain_scenario(n)]
    assert {"multilevel-case1", "multilevel-upright"} <= set(names)
    for name in names:
        s = load_chain_scenario(name)
        again = parse_chain_scenario(tomllib.loads(scenario_to_toml(s)), base_dir="/")
        assert again == s


def test_run_matches_the_api(chain):
    s = parse_chain_scenario(tomllib.loads(SMALL.format(mode="independent")), base_dir=".")
    run = run_chain_scenario(s)
    C = mode_matrix(chain, "rhythm")
    m = run.task.motion
    ref = chain_static_optimization(chain, m.q @ C.T, m.qd @ C.T, m.qdd @ C.T)
    assert np.array_equal(run.result.activation, ref.activation)
    assert np.array_equal(run.result.loads.compression, ref.loads.compression)
    st = chain_stiffness(chain, m.q @ C.T, ref.force, bergmark_q=10.0, C=np.eye(15))
    assert np.allclose(run.stiffness.min_eigenvalue, st.min_eigenvalue, rtol=1e-12, atol=1e-9)
    # The state matrix along the motion: the open loop of the motion's linearisation at
    # every frame (its own tests: central differences of the equations of motion).
    frames = np.array([0, 7, 13, m.n_frames - 1])
    loop = chain_motion_loop(
        chain,
        m.q @ C.T,
        m.qd @ C.T,
        m.qdd @ C.T,
        ref.activation,
        chain_reflex_gains(chain, gain=0.0),
        bergmark_q=10.0,
        frames=frames,
    )
    np.testing.assert_allclose(
        run.state_abscissa[frames],
        np.linalg.eigvals(loop.A0).real.max(axis=1),
        rtol=1e-12,
        atol=1e-12,
    )


def test_the_chain_matrices_take_a_known_hessian(chain):
    q = mode_matrix(chain, "rhythm") @ np.radians([[-20.0, 5.0, 0.0], [-40.0, 0.0, 5.0]]).T
    q = q.T
    res = chain_static_optimization(chain, q)
    damping = res.problems.muscle.dforce_dvelocity(res.activation)
    K = chain_stiffness(chain, q, res.force, bergmark_q=10.0).hessian
    fresh = chain_matrices(chain, q, res.force, damping, bergmark_q=10.0)
    known = chain_matrices(chain, q, res.force, damping, bergmark_q=10.0, stiffness=K)
    for a, b in zip(fresh, known):
        assert np.array_equal(a, b)
    with pytest.raises(ValueError, match="stiffness must have shape"):
        chain_matrices(chain, q, res.force, damping, bergmark_q=10.0, stiffness=K[:, :3, :3])


def test_floor_curve_brackets_the_least_stabilising_floor(chain):
    """Upright, Bergmark q = 10: the smallest eigenvalue grows with the floor and changes
    sign between the floors around the bisection's answer."""
    q = np.zeros(15)
    least = minimum_stabilising_coactivation(chain, q, bergmark_q=10.0)
    c = least.coactivation
    assert 0.0 < c < 0.05
    curve = floor_curve(
        chain, q, [0.0, 0.5 * c, c - 2e-4, c + 2e-4, 2 * c], bergmark_q=10.0, mode="independent"
    )
    lam = [p.min_eigenvalue for p in curve]
    assert all(p.feasible for p in curve)
    assert np.all(np.diff(lam) > 0.0)
    assert lam[2] < 0.0 <= lam[3]
    assert curve[0].min_eigenvalue == pytest.approx(least.unassisted_min_eigenvalue, rel=1e-9)


# --------------------------------------------------------------------------- command line


def test_upright_scenario_writes_its_folder(tmp_path, capsys, chain):
    out = tmp_path / "up"
    code, stdout, _ = _run(capsys, "run", "multilevel-upright", "--out", out, "--no-figures")
    assert code == 0, stdout
    for name in (
        "scenario.toml",
        "meta.json",
        "kinematics.csv",
        "net_moment.csv",
        "joint_load.csv",
        "activation.csv",
        "force_total_N.csv",
        "status.csv",
        "stability.csv",
        "level_residual.csv",
        "coactivation_curve.csv",
        "coactivation_minimum.csv",
        "stable/activation.csv",
        "stable/joint_load.csv",
    ):
        assert (out / name).is_file(), name
    least = {float(r["bergmark_q"]): r for r in _rows(out / "coactivation_minimum.csv")}
    for qb in (5.0, 10.0, 20.0, 40.0):
        ref = minimum_stabilising_coactivation(chain, np.zeros(15), bergmark_q=qb)
        assert float(least[qb]["least_stabilising_floor_percent"]) == pytest.approx(
            100.0 * ref.coactivation, rel=1e-5, abs=1e-9
        )
        assert least[qb]["weakest_level_without_floor"] == ref.buckling_level
    load = _rows(out / "joint_load.csv")[0]
    ref = chain_static_optimization(chain, np.zeros((1, 15)))
    for j, key in enumerate(LEVEL_KEYS):
        assert float(load[f"{key}_compression_N"]) == pytest.approx(
            ref.loads.compression[0, j], rel=1e-8
        )
    meta = json.loads((out / "meta.json").read_text())
    assert meta["kind"] == "chain" and meta["feasible"] and meta["n_frames"] == 2
    # The certified stabilising recruitment: stable, cheaper than the uniform floor.
    stable = _rows(out / "stable" / "status.csv")[0]
    assert stable["status"] == "OPTIMAL" and float(stable["min_eig_Nm_per_rad"]) > -1e-6
    # The state matrix (at rest: with the fascicles' damping, the Hessian's sign by
    # Kelvin-Tait-Chetaev): the plain recruitment diverges (+2.45 1/s,
    # docs/multilevel.md), the certified one does not (margin 0: just on the stable side).
    plain_abscissa = float(_rows(out / "stability.csv")[0]["max_real_eig_per_s"])
    assert plain_abscissa == pytest.approx(2.454, abs=1e-3)
    assert -1e-4 < float(stable["max_real_eig_per_s"]) < 0.0
    assert "state matrix along the motion: largest real part of its eigenvalues 2.45" in stdout
    floor = minimum_stabilising_coactivation(chain, np.zeros(15), bergmark_q=10.0)
    assert floor.result is not None
    floor_cost = float(np.sum(floor.result.activation**2))
    assert float(stable["plain_sum_a2"]) < float(stable["sum_a2"]) < floor_cost
    assert set(meta["summary"]["levels"]) == set(LEVELS)
    assert all(r["status"] == "OPTIMAL" for r in _rows(out / "status.csv"))
    # The delay-margin analysis with the paper's g = 300 and delays up to 20 ms: the plain
    # recruitment's loop is unstable (+0.52 1/s, docs/multilevel.md) and no reachable
    # stiffness margin of the certified recruitment makes it stable.
    (delayed,) = _rows(out / "coactivation_delay_margin.csv")
    assert delayed["outcome"] == "unreachable" and delayed["delay_margin_ms"] == "20"
    assert float(delayed["plain_worst_max_real_per_s"]) == pytest.approx(0.5229, abs=1e-3)
    assert 0.0 < float(delayed["worst_max_real_per_s"]) < 0.5229
    (summary,) = meta["summary"]["delay_coactivation"]
    assert summary["outcome"] == "unreachable" and summary["bergmark_q"] == 10.0
    assert "reflex delays up to 20 ms: unreachable" in stdout


def test_rhythm_run_reports_residuals_and_rerun_is_identical(tmp_path, capsys):
    s = _write(tmp_path, SMALL.format(mode="rhythm"))
    a, b = tmp_path / "a", tmp_path / "b"
    assert _run(capsys, "run", s, "--out", a, "--no-figures")[0] == 0
    # The resolved scenario reruns the same numbers bit for bit.
    assert _run(capsys, "run", a / "scenario.toml", "--out", b, "--no-figures")[0] == 0
    for name in ("activation.csv", "joint_load.csv", "level_residual.csv", "stability.csv"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name
    residual = _rows(a / "level_residual.csv")
    assert max(abs(float(r["L5_S1_residual_flexion_Nm"])) for r in residual) > 0.1


def test_eigenvalue_criterion_run_writes_its_folder_and_matches_the_api(tmp_path, capsys, chain):
    """``[stability] criterion = "eigenvalue"``: ``stable_eigenvalue/`` next to the certified
    ``stable/``, the numbers of chain_eigenvalue_optimization on the same motion."""
    s = _write(
        tmp_path,
        SMALL.format(mode="rhythm")
        + '[stability]\nenabled = true\ncriterion = "eigenvalue"\ndecay_per_s = 0.05\n',
    )
    out = tmp_path / "ev"
    code, stdout, err = _run(capsys, "run", s, "--out", out, "--no-figures")
    assert code == 0, err
    assert "eigenvalue criterion (max Re eig A <= -0.05 1/s)" in stdout
    rows = _rows(out / "stable_eigenvalue" / "status.csv")
    assert (out / "stable" / "status.csv").exists()
    task = build_chain_task(load_chain_scenario(s))
    api = chain_eigenvalue_optimization(
        chain, task.q, task.qd, task.qdd, bergmark_q=10.0, mode="rhythm", decay=0.05,
        consecutive=True,
    )  # fmt: skip
    assert [r["status"] for r in rows] == [Status(int(x)).name for x in api.status]
    assert [r["source"] for r in rows] == list(api.source)
    np.testing.assert_allclose(
        [float(r["max_real_eig_per_s"]) for r in rows], api.abscissa, rtol=1e-5, atol=1e-9
    )
    assert all(float(r["max_real_eig_per_s"]) <= -0.05 + 1e-6 for r in rows)
    assert {r["source"] for r in rows} >= {"slsqp"}
    activation = _rows(out / "stable_eigenvalue" / "activation.csv")
    np.testing.assert_array_equal(
        [[float(v) for k, v in r.items() if k != "time_s"] for r in activation], api.activation
    )
    meta = json.loads((out / "meta.json").read_text())
    summary = meta["summary"]["stable_eigenvalue"]
    assert summary["threshold_per_s"] == 0.05 and meta["feasible"]
    assert sum(summary["frames_per_source"].values()) == len(rows)
    # The resolved scenario (criterion and decay written out) reruns the same bytes.
    again = tmp_path / "again"
    assert _run(capsys, "run", out / "scenario.toml", "--out", again, "--no-figures")[0] == 0
    for name in ("status.csv", "activation.csv", "joint_load.csv"):
        assert (again / "stable_eigenvalue" / name).read_bytes() == (
            out / "stable_eigenvalue" / name
        ).read_bytes()


def test_damping_margin_of_the_certified_recruitment(tmp_path, capsys):
    """``damping_margin_Nms_per_rad``: every frame of ``stable/`` certified with the
    fascicles' damping at least the margin (the rhythm's upright 0.28 N·m·s/rad without)."""
    s = _write(
        tmp_path,
        SMALL.format(mode="rhythm")
        + "[stability]\nenabled = true\ndamping_margin_Nms_per_rad = 0.5\n",
    )
    out = tmp_path / "d"
    code, stdout, err = _run(capsys, "run", s, "--out", out, "--no-figures")
    assert code == 0, err
    assert "damping >= 0.5 N·m·s/rad" in stdout
    rows = _rows(out / "stable" / "status.csv")
    assert all(r["status"] == "OPTIMAL" for r in rows)
    assert min(float(r["damping_min_eig_Nms_per_rad"]) for r in rows) >= 0.5 - 1e-6
    summary = json.loads((out / "meta.json").read_text())["summary"]["stable"]
    assert summary["damping_margin_Nms_per_rad"] == 0.5
    assert summary["smallest_damping_eigenvalue_Nms_per_rad"] >= 0.5 - 1e-6


def test_run_draws_the_chain_figures(tmp_path, capsys):
    s = _write(
        tmp_path,
        SMALL.format(mode="independent")
        + "[coactivation]\nenabled = true\nbergmark_q = [10.0]\nfloors_percent = [0.0, 1.0]\n",
    )
    out = tmp_path / "fig"
    assert _run(capsys, "run", s, "--out", out)[0] == 0
    names = sorted(p.name for p in (out / "figures").iterdir())
    assert names == ["coactivation.png", "level_loads.png", "level_moments.png", "stability.png"]


def test_existing_folder_needs_overwrite(tmp_path, capsys):
    s = _write(tmp_path, SMALL.format(mode="rhythm"))
    out = tmp_path / "o"
    out.mkdir()
    (out / "mine.txt").write_text("user data")
    code, _, err = _run(capsys, "run", s, "--out", out, "--no-figures")
    assert code == 2 and "exists" in err
    assert [p.name for p in out.iterdir()] == ["mine.txt"]


def _sources(tmp_path: Path) -> Path:
    base = bundled_path(christophy.DATA_DIR)
    for name in (christophy.OSIM_FILE, christophy.MUSCLE_FILE, christophy.STIFFNESS_FILE):
        shutil.copy(base / name, tmp_path / name)
    return tmp_path


def _with_sources(tmp_path: Path) -> Path:
    chain = (
        f'[chain]\nskeleton_file = "{christophy.OSIM_FILE}"\n'
        f'muscle_file = "{christophy.MUSCLE_FILE}"\n'
        f'stiffness_file = "{christophy.STIFFNESS_FILE}"\n'
    )
    text = SMALL.format(mode="independent").replace('[chain]\nmode = "independent"\n', chain)
    return _write(tmp_path, text)


def _edit(path: Path, old: str, new: str) -> None:
    text = path.read_text()
    assert old in text
    path.write_text(text.replace(old, new, 1))


@pytest.mark.parametrize(
    ("label", "file", "old", "new", "match"),
    [
        ("joint", christophy.OSIM_FILE, '"L3_L4_IVDjnt"', '"L3_L4_other"', "L3_L4_IVDjnt"),
        ("segment", christophy.MUSCLE_FILE, "segment lumbar1\n", "segment femur\n", "femur"),
        ("stiffness", christophy.STIFFNESS_FILE, "L2-L3", "L9-L9", "L9-L9"),
        (
            "nan point",
            christophy.MUSCLE_FILE,
            "-0.023250000000 0.014658400000 0.022625160000 segment lumbar1",
            "nan 0.014658400000 0.022625160000 segment lumbar1",
            "fascicle 'Ps_L1_TP_r': path point [nan, 0.0146584, 0.02262516] is not finite",
        ),
        (
            "force",
            christophy.MUSCLE_FILE,
            "max_force 28.000000000000",
            "max_force -28",
            "fascicle 'Ps_L1_TP_r': max_force must be a number > 0 N, got '-28'",
        ),
    ],
)
def test_bad_source_files_exit_2_naming_what_is_wrong(
    tmp_path, capsys, label, file, old, new, match
):
    scenario = _with_sources(_sources(tmp_path))
    _edit(tmp_path / file, old, new)
    out = tmp_path / "out"
    code, _, err = _run(capsys, "run", scenario, "--out", out)
    assert code == 2, err
    assert err.startswith("spinestab: error: ") and match in err and "Traceback" not in err
    assert not out.exists()


def test_a_muscle_file_cut_inside_a_fascicle_is_refused(tmp_path, capsys):
    """A muscle file cut short inside its last fascicle (no endmuscle) ran "all optimal"
    with that fascicle silently missing; it is refused, naming the line."""
    scenario = _with_sources(_sources(tmp_path))
    path = tmp_path / christophy.MUSCLE_FILE
    text = path.read_text()
    path.write_text(text[: text.rindex("endmuscle")])
    code, _, err = _run(capsys, "run", scenario, "--out", tmp_path / "out")
    assert code == 2 and "has no endmuscle (the file is cut short?)" in err
    assert not (tmp_path / "out").exists()


def test_the_source_copies_themselves_run(tmp_path, capsys):
    scenario = _with_sources(_sources(tmp_path))
    assert _run(capsys, "run", scenario, "--out", tmp_path / "ok", "--no-figures")[0] == 0


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (('mode = "independent"', 'mode = "l4l5"'), "mode"),
        (('mode = "independent"', 'mode = "independent"\nq = 3.0'), "unknown key"),
        (('mode = "independent"', 'mode = "independent"\nbergmark_q = -1.0'), "bergmark_q"),
        (('mode = "independent"', 'skeleton_file = "x.osim"'), "all three"),
        (("flexion = 30.0", "flexion = 130.0"), "flexion"),
        (("[chain]", "[chian]"), "chian"),
        (("[chain]", "[delay_coactivation]\ndelay_margin_ms = -5.0\n[chain]"), "delay_margin_ms"),
        (("[chain]", "[delay_coactivation]\nbergmark_q = [0.0]\n[chain]"), "bergmark_q"),
        (
            ("[chain]", "[delay_coactivation]\nenabled = true\nat_s = [5.0]\n[chain]"),
            "[delay_coactivation] at_s: 5 s is outside the motion",
        ),
        (
            ("[chain]", "[coactivation]\nenabled = true\nat_s = [0.1, 2.0]\n[chain]"),
            "[coactivation] at_s: 2 s is outside the motion",
        ),
        (("[chain]", '[stability]\ncriterion = "eigen"\n[chain]'), "stability.criterion"),
        (("[chain]", "[stability]\ndecay_per_s = 0.5\n[chain]"), 'criterion = "energy"'),
        (
            ("[chain]", "[stability]\ndamping_margin_Nms_per_rad = -0.1\n[chain]"),
            "stability.damping_margin_Nms_per_rad",
        ),
        (
            ("[chain]", '[stability]\ncriterion = "eigenvalue"\ndecay_per_s = -1.0\n[chain]'),
            "stability.decay_per_s",
        ),
    ],
)
def test_bad_chain_scenarios_exit_2(tmp_path, capsys, change, match):
    s = _write(tmp_path, SMALL.format(mode="independent").replace(*change))
    (tmp_path / "x.osim").write_text("<OpenSimDocument/>")
    out = tmp_path / "out"
    code, _, err = _run(capsys, "run", s, "--out", out)
    assert code == 2, err
    assert match in err and "Traceback" not in err
    assert not out.exists()


def test_single_joint_commands_refuse_a_chain_scenario(capsys, tmp_path):
    code, _, err = _run(capsys, "qstudy", "multilevel-upright", "--out", str(tmp_path / "q"))
    assert code == 2 and "[chain]" in err and "spinestab run" in err
    # A chain study varies the forward run, which quiet standing does not have.
    code, _, err = _run(capsys, "study", "multilevel-upright", "--out", str(tmp_path / "s"))
    assert code == 2 and "a chain study varies the forward run; the scenario has none" in err
    assert not any(tmp_path.iterdir())


def test_scenarios_lists_the_chain_ones(capsys):
    code, out, _ = _run(capsys, "scenarios")
    assert code == 0
    line = next(s for s in out.splitlines() if s.startswith("multilevel-upright"))
    assert "lumbar chain" in line


def test_chain_run_in_a_real_subprocess(tmp_path):
    """A real process with an empty kernel cache (the first run after installation): the
    compile of the chain's kernels is its own announced phase, not silence."""
    exe = Path(sys.executable).with_name("spinestab")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "spinestab.cli"]
    s = _write(tmp_path, SMALL.format(mode="rhythm"))
    out = tmp_path / "sub"
    proc = subprocess.run(
        cmd + ["run", str(s), "--out", str(out), "--no-figures"],
        capture_output=True,
        text=True,
        timeout=300,
        env=dict(os.environ, NUMBA_CACHE_DIR=str(tmp_path / "numba-cache")),
    )
    assert proc.returncode == 0, proc.stderr
    if importlib.util.find_spec("numba") is not None:
        assert "compiling the chain kernels (once after installation) ..." in proc.stderr
    assert "L5-S1: peak compression" in proc.stdout
    assert (out / "meta.json").is_file()


FORWARD = """
name = "chain-forward"
[chain]
mode = "rhythm"
[motion]
type = "point_to_point"
target_deg = { flexion = 20.0 }
duration_s = 0.3
rate_hz = 200.0
[reflex]
enabled = true
gain = 100.0
groups = { IL = { gain = 200.0 } }
[perturbation]
enabled = true
magnitude_Nm = 10.0
onset_s = 0.05
duration_s = 0.05
"""


def test_forward_run_of_a_chain_scenario_matches_the_api(tmp_path, capsys, chain):
    from spinestab.forward.chain_simulate import simulate_chain
    from spinestab.forward.perturbation import Perturbation
    from spinestab.forward.reflex import reflex_gains

    s = _write(tmp_path, FORWARD)
    out = tmp_path / "fwd"
    code, stdout, _ = _run(capsys, "run", s, "--out", out, "--no-figures")
    assert code == 0, stdout
    assert "forward run: end position error" in stdout
    run = run_chain_scenario(load_chain_scenario(s))
    m = run.task.motion
    C = mode_matrix(chain, "rhythm")
    ff = chain_static_optimization(chain, m.q @ C.T, m.qd @ C.T, m.qdd @ C.T, mode="rhythm")
    gains = reflex_gains(chain, gain=100.0, groups={"IL": {"gain": 200.0}})
    pulse = Perturbation(magnitude=10.0, onset=0.05, duration=0.05)
    ref = simulate_chain(chain, ff, m.time, m.q @ C.T, m.qd @ C.T, reflex=gains, perturbation=pulse)
    assert run.forward is not None
    assert np.array_equal(run.forward.q, ref.q)
    rows = _rows(out / "forward" / "joint_load.csv")
    written = np.array([float(r["L5_S1_compression_N"]) for r in rows])
    assert np.allclose(written, ref.loads.compression[:, 0], rtol=1e-8)
    # The pulse reaches the feedback only after onset + delay.
    calm = simulate_chain(chain, ff, m.time, m.q @ C.T, m.qd @ C.T, reflex=gains)
    before = m.time <= 0.05 + 0.02 + 1e-9
    assert np.array_equal(calm.feedback_activation[before], ref.feedback_activation[before])
    assert not np.array_equal(calm.feedback_activation, ref.feedback_activation)


@pytest.mark.parametrize(
    ("change", "match"),
    [
        (("groups = { IL = { gain = 200.0 } }", "groups = { XX = { gain = 200.0 } }"), "XX"),
        (("gain = 100.0\n", "gain = 100.0\ndelay_ms = 400.0\n"), "delay"),
        (("onset_s = 0.05", "onset_s = 0.5"), "onset"),
    ],
)
def test_bad_forward_sections_exit_2(tmp_path, capsys, change, match):
    s = _write(tmp_path, FORWARD.replace(*change))
    out = tmp_path / "out"
    code, _, err = _run(capsys, "run", s, "--out", out)
    assert code == 2 and match in err and "Traceback" not in err, err
    assert not out.exists()
