"""The command line: exit codes, files written, error lines, resolved-scenario round trip."""

from __future__ import annotations

import csv
import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import spinestab
from spinestab import cli
from spinestab.errors import InputError
from spinestab.scenario.build import build
from spinestab.scenario.document import load_scenario, scenario_to_toml, with_motion_rate
from spinestab.status import Status
from test_config import (
    MODEL_HEADER,
    SMALL_MOTION,
    needs_bundled,
    small_model_rows,
    write_model,
    write_scenario,
)

#: The small model's weight moment at 20 deg of flexion, held still: the muscles must
#: supply m g d sin(20 deg) of extension. [N·m]
HOLD_EXTENSION_NM = 350.0 * 0.35 * math.sin(math.radians(20.0))
#: Inverse dynamics and the QP are exact to rounding. [N·m]
ATOL_MOMENT = 1e-9

MUSCLE_TABLES = (
    "activation.csv",
    "force_total_N.csv",
    "force_active_N.csv",
    "force_passive_N.csv",
    "muscle_length_m.csv",
    "muscle_velocity_m_per_s.csv",
    "moment_arm_flexion_m.csv",
    "moment_arm_lateral_bend_right_m.csv",
    "moment_arm_axial_rotation_left_m.csv",
)
UNIT_SUFFIXES = ("_s", "_deg", "_deg_per_s", "_deg_per_s2", "_Nm", "_N")


def _header(path: Path) -> list[str]:
    with open(path, newline="", encoding="utf-8") as fh:
        return next(csv.reader(fh))


def _rows(path: Path) -> list[dict]:
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def _run(capsys, *argv) -> tuple[int, str, str]:
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def _assert_one_error_line(err: str, match: str) -> None:
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("spinestab: error: ") and match in lines[0], lines[0]


@pytest.fixture
def scenario(tmp_path) -> Path:
    return write_scenario(tmp_path, SMALL_MOTION + "hold_after_s = 0.25\n")


def test_run_writes_a_self_describing_folder(tmp_path, capsys, scenario):
    out = tmp_path / "run"
    code, stdout, err = _run(capsys, "run", scenario, "--out", out)
    assert code == 0, err
    assert f"wrote {out}" in stdout and "all optimal" in stdout
    expected = {
        "scenario.toml",
        "model.csv",
        "meta.json",
        "kinematics.csv",
        "net_moment.csv",
        "joint_load.csv",
        "status.csv",
        "stability.csv",
        "figures",
        ".spinestab-result.json",  # the marker that lets --overwrite replace it
        *MUSCLE_TABLES,
    }
    # Every per-frame table also as an OpenSim storage file, and the coordinates as a .mot.
    per_frame = {n for n in expected if n.endswith(".csv") and n not in ("model.csv", "status.csv")}
    expected |= {n.replace(".csv", ".sto") for n in per_frame} | {"coordinates.mot"}
    assert expected == {p.name for p in out.iterdir()}
    assert {p.name for p in (out / "figures").iterdir()} == {
        "kinematics.png",
        "activation.png",
        "force.png",
        "joint_load.png",
        "stability.png",
    }
    assert not list(tmp_path.glob(".run*"))  # no temporary folder left

    meta = json.loads((out / "meta.json").read_text())
    assert meta["spinestab_version"] == spinestab.__version__
    assert meta["numpy_version"] == np.__version__ and meta["scipy_version"]
    assert meta["started_utc"].endswith("+00:00") and meta["wall_time_s"] > 0
    assert meta["n_frames"] == 26 and meta["solver"]["frames_per_status"]["OPTIMAL"] == 26
    # Every status by name, zero counts included.
    assert list(meta["solver"]["frames_per_status"]) == [s.name for s in Status]
    assert meta["solver"]["iterations_total"] > 0

    status = _rows(out / "status.csv")
    assert len(status) == 26 and {r["status"] for r in status} == {"OPTIMAL"}
    assert [int(r["frame"]) for r in status] == list(range(26))


def test_column_headers_carry_units(tmp_path, capsys, scenario):
    out = tmp_path / "run"
    assert _run(capsys, "run", scenario, "--out", out, "--no-figures")[0] == 0
    assert not (out / "figures").exists()
    assert _header(out / "kinematics.csv") == [
        "time_s",
        "flexion_deg",
        "lateral_bend_right_deg",
        "axial_rotation_left_deg",
        "flexion_deg_per_s",
        "lateral_bend_right_deg_per_s",
        "axial_rotation_left_deg_per_s",
        "flexion_deg_per_s2",
        "lateral_bend_right_deg_per_s2",
        "axial_rotation_left_deg_per_s2",
    ]
    assert _header(out / "net_moment.csv") == [
        "time_s",
        "moment_flexion_Nm",
        "moment_lateral_bend_right_Nm",
        "moment_axial_rotation_left_Nm",
        "lumbar_extension_moment_Nm",
        "lumbar_bending_moment_Nm",
        "lumbar_rotation_moment_Nm",
    ]
    assert _header(out / "joint_load.csv") == [
        "time_s",
        "compression_N",
        "shear_anterior_N",
        "shear_lateral_right_N",
        "shear_total_N",
        "compression_over_action_limit_N",
        "compression_over_maximum_permissible_limit_N",
        "shear_over_limit_N",
    ]
    names = [r[0] for r in small_model_rows()]
    for table in MUSCLE_TABLES:  # unit in the file name, muscle names as columns
        assert _header(out / table) == ["time_s", *names]
    numeric = [
        h
        for h in _header(out / "status.csv")
        if h
        not in (
            "frame",
            "status",
            "kkt_residual",
            "iterations",
            "saturated_upper",
            "n_saturated_lower",
        )
    ]
    assert numeric and all(h.endswith(UNIT_SUFFIXES) for h in numeric)


def test_outputs_use_clinical_signs(tmp_path, capsys, scenario):
    out = tmp_path / "run"
    assert _run(capsys, "run", scenario, "--out", out, "--no-figures")[0] == 0
    kin = np.loadtxt(out / "kinematics.csv", delimiter=",", skiprows=1)
    assert kin[-1, 1] == pytest.approx(20.0) and np.all(kin[:, 4] >= 0)  # flexion positive
    moment = np.loadtxt(out / "net_moment.csv", delimiter=",", skiprows=1)
    # held at 20 deg flexion the net moment is extensor (negative flexion moment)
    np.testing.assert_allclose(moment[-1, 1:4], [-HOLD_EXTENSION_NM, 0.0, 0.0], atol=ATOL_MOMENT)
    # In the sagittal plane the generalised extension moment is the extensor moment.
    np.testing.assert_allclose(moment[:, 4], -moment[:, 1], atol=1e-9)
    arm = np.loadtxt(out / "moment_arm_flexion_m.csv", delimiter=",", skiprows=1)
    names = _header(out / "moment_arm_flexion_m.csv")
    assert arm[0, names.index("RA_r")] > 0 > arm[0, names.index("LT_r")]  # flexors positive
    load = np.loadtxt(out / "joint_load.csv", delimiter=",", skiprows=1)
    assert np.all(load[:, 1] > 0)  # compressive


def test_resolved_scenario_reruns_bit_for_bit(tmp_path, capsys, scenario):
    first, second = tmp_path / "first", tmp_path / "second"
    assert _run(capsys, "run", scenario, "--out", first, "--no-figures")[0] == 0
    # move the original away: the resolved file must not depend on the scenario's folder
    moved = tmp_path / "elsewhere"
    moved.mkdir()
    shutil.move(str(scenario), moved / scenario.name)
    assert _run(capsys, "run", first / "scenario.toml", "--out", second, "--no-figures")[0] == 0
    for name in ("activation.csv", "force_total_N.csv", "status.csv", "scenario.toml"):
        assert (first / name).read_bytes() == (second / name).read_bytes(), name
    a1 = np.loadtxt(first / "activation.csv", delimiter=",", skiprows=1)
    assert np.all((a1[:, 1:] >= 0) & (a1[:, 1:] <= 1)) and a1[:, 1:].max() > 0


@needs_bundled
def test_bundled_case1_runs_with_default_out_dir(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    code, stdout, err = _run(capsys, "run", "case1", "--no-figures")
    assert code == 0, err
    out = tmp_path / "out" / "case1"
    moment = np.loadtxt(out / "net_moment.csv", delimiter=",", skiprows=1)
    # NOTES §4 (J = 5.3 kg m^2): peak flexor ~27 N·m at ~0.19 s, extensor 106.1 N·m at 1 s
    k = int(np.argmax(moment[:, 1]))
    assert moment[k, 1] == pytest.approx(27.0, abs=0.5) and moment[k, 0] == pytest.approx(
        0.19, abs=0.01
    )
    assert moment[-1, 1] == pytest.approx(-106.1, abs=0.1)


def test_existing_folder_needs_overwrite(tmp_path, capsys, scenario):
    out = tmp_path / "run"
    assert _run(capsys, "run", scenario, "--out", out, "--no-figures")[0] == 0
    first = (out / "activation.csv").read_bytes()
    code, _, err = _run(capsys, "run", scenario, "--out", out, "--no-figures")
    assert code == 2
    _assert_one_error_line(err, "already exists (use --overwrite")
    assert _run(capsys, "run", scenario, "--out", out, "--no-figures", "--overwrite")[0] == 0
    assert (out / "activation.csv").read_bytes() == first


def test_overwrite_never_replaces_a_folder_spinestab_did_not_write(tmp_path, capsys, scenario):
    out = tmp_path / "run"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    for extra in ((), ("--overwrite",)):
        code, _, err = _run(capsys, "run", scenario, "--out", out, "--no-figures", *extra)
        assert code == 2
        _assert_one_error_line(err, "was not written by spinestab")
        assert "keep.txt" in err
        assert sorted(p.name for p in out.iterdir()) == ["keep.txt"]


def test_failed_frames_exit_1_and_still_write(tmp_path, capsys):
    write_model(tmp_path / "model.csv", small_model_rows(pcsa_scale=0.01))  # far too weak
    scenario = write_scenario(tmp_path)
    out = tmp_path / "run"
    code, stdout, err = _run(capsys, "run", scenario, "--out", out, "--no-figures")
    assert code == 1
    assert "frames not solved to optimality" in err and "INFEASIBLE" in err
    status = _rows(out / "status.csv")
    bad = [r for r in status if r["status"] == "INFEASIBLE"]
    assert bad and any(float(r["missing_flexion_Nm"]) != 0 for r in bad)
    assert any(r["saturated_upper"] for r in bad)
    meta = json.loads((out / "meta.json").read_text())
    assert meta["feasible"] is False and meta["solver"]["frames_per_status"]["INFEASIBLE"] == len(
        bad
    )


def test_strict_failure_writes_nothing(tmp_path, capsys):
    write_model(tmp_path / "model.csv", small_model_rows(pcsa_scale=0.01))
    scenario = write_scenario(tmp_path, SMALL_MOTION + "[optimization]\nstrict = true\n")
    out = tmp_path / "run"
    code, _, err = _run(capsys, "run", scenario, "--out", out)
    assert code == 1 and "strict run stopped" in err
    assert not out.exists() and not list(tmp_path.glob(".run*"))


def _bad_rows(change):
    rows = small_model_rows()
    change(rows)
    return rows


BAD_MODELS = [
    (
        "missing column",
        MODEL_HEADER[:-1],
        [r[:-1] for r in small_model_rows()],
        "missing column(s) passive_slack_length_m",
    ),
    (
        "non-numeric",
        None,
        _bad_rows(lambda r: r[1].__setitem__(9, "big")),
        "column 'pcsa_cm2': 'big' is not a number",
    ),
    (
        "NaN",
        None,
        _bad_rows(lambda r: r[2].__setitem__(4, "nan")),
        "column 'origin_y_m': 'nan' is not finite",
    ),
    (
        "PCSA zero",
        None,
        _bad_rows(lambda r: r[0].__setitem__(9, 0.0)),
        "column 'pcsa_cm2': '0.0' is outside the physical range (0, 200] cm^2",
    ),
    (
        "PCSA negative",
        None,
        _bad_rows(lambda r: r[0].__setitem__(9, -1.0)),
        "column 'pcsa_cm2': '-1.0' is outside the physical range (0, 200] cm^2",
    ),
    (
        "origin = insertion",
        None,
        _bad_rows(lambda r: r[3].__setitem__(slice(6, 9), r[3][3:6])),
        "less than 1 mm apart",
    ),
    (
        "duplicate names",
        None,
        _bad_rows(lambda r: r[1].__setitem__(0, r[0][0])),
        "duplicate muscle name 'RA_r'",
    ),
]


@pytest.mark.parametrize("label, header, rows, match", BAD_MODELS, ids=[b[0] for b in BAD_MODELS])
def test_bad_model_csv_exits_2_and_writes_nothing(tmp_path, capsys, label, header, rows, match):
    write_model(tmp_path / "model.csv", rows, header)
    scenario = write_scenario(tmp_path)
    out = tmp_path / "run"
    code, stdout, err = _run(capsys, "run", scenario, "--out", out)
    assert code == 2 and stdout == ""
    _assert_one_error_line(err, match)
    assert "Traceback" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.csv", "small.toml"]
    code, _, err = _run(capsys, "check-model", tmp_path / "model.csv")
    assert code == 2
    _assert_one_error_line(err, match)


def test_bad_scenario_exits_2(tmp_path, capsys):
    scenario = write_scenario(tmp_path, SMALL_MOTION.replace("duration_s = 1.0", "duration_s = -1"))
    code, _, err = _run(capsys, "run", scenario, "--out", tmp_path / "run")
    assert code == 2
    _assert_one_error_line(err, "motion.duration_s = -1.0 s is outside the allowed range > 0")
    assert not (tmp_path / "run").exists()


def test_debug_shows_the_traceback(tmp_path, capsys):
    scenario = write_scenario(tmp_path, SMALL_MOTION.replace("rate_hz = 20.0", "rate_hz = 0"))
    with pytest.raises(InputError, match="rate_hz"):
        cli.main(["--debug", "run", str(scenario)])
    with pytest.raises(InputError, match="rate_hz"):
        cli.main(["run", str(scenario), "--debug"])


@pytest.mark.parametrize(
    "argv, match",
    [
        ([], "the following arguments are required: COMMAND"),
        (["run"], "the following arguments are required: SCENARIO"),
        (["fly"], "invalid choice: 'fly'"),
        (["run", "x.toml", "--bogus"], "unrecognized arguments: --bogus"),
        (["run", "no_such_scenario"], "no scenario file 'no_such_scenario'"),
    ],
)
def test_usage_errors_exit_2(capsys, argv, match):
    code, _, err = _run(capsys, *argv)
    assert code == 2
    _assert_one_error_line(err, match)


def test_version(capsys):
    code, out, _ = _run(capsys, "--version")
    assert code == 0 and out.strip() == f"spinestab {spinestab.__version__}"


def test_scenarios_lists_bundled(capsys):
    code, out, _ = _run(capsys, "scenarios")
    names = [line.split()[0] for line in out.splitlines()]
    assert code == 0 and {"case1", "case1-stable", "combined3d"} <= set(names)
    # Every name stands apart from its description, the longest too.
    from spinestab.scenario.document import bundled_scenarios

    assert names == bundled_scenarios()
    assert "60 deg flexion" in out


def test_check_model_table(tmp_path, capsys):
    # One flexor 10 cm from the joint: 0.55 MPa * 10 cm^2 = 550 N, arm +10 cm, so the
    # maximum flexion moment is 55 N·m (f_L = 1 at the optimal length; no passive force
    # at the slack length).
    rows = [
        ["flex", "RA", "r", 0.10, -0.10, 0.0, 0.10, 0.20, 0.0, 10.0, 0.30, 0.30],
        ["ext", "LT", "r", -0.05, -0.10, 0.0, -0.05, 0.20, 0.0, 20.0, 0.30, 0.30],
    ]
    path = write_model(tmp_path / "two.csv", rows)
    code, out, _ = _run(capsys, "check-model", path)
    assert code == 0
    lines = out.splitlines()
    flex = next(line for line in lines if line.startswith("flex "))
    assert flex.split() == ["flex", "RA", "r", "10.000", "550.0", "0.3000", "10.00", "0.00", "0.00"]
    ext = next(line for line in lines if line.startswith("ext "))
    assert ext.split()[6] == "-5.00"
    moments = {line.split("  ")[1].strip(): line for line in lines if "N·m" in line}
    assert "55.0 N·m" in moments["flexion"] and "55.0 N·m" in moments["extension"]
    assert any(line.startswith("RA") and "550.0" in line for line in lines)  # group totals


@needs_bundled
def test_check_model_bundled(capsys):
    code, out, _ = _run(capsys, "check-model")
    assert code == 0 and "bundled model: 48 muscles" in out
    assert out.count("N·m") == 4


def test_help_subprocess():
    exe = Path(sys.executable).with_name("spinestab")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "spinestab"]
    proc = subprocess.run(cmd + ["--help"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0
    assert "run" in proc.stdout and "check-model" in proc.stdout and "scenarios" in proc.stdout
    assert "qstudy" in proc.stdout


@pytest.mark.parametrize("given", [None, "3"])
def test_the_cli_runs_blas_on_one_thread_unless_told_otherwise(given):
    # Set before numpy loads BLAS (which reads it once); a user's own setting wins.
    import os

    env = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
    if given is not None:
        env["OPENBLAS_NUM_THREADS"] = given
    probe = (
        "import os, sys\n"
        "import spinestab.cli\n"
        "assert 'numpy' in sys.modules\n"
        "print(os.environ['OPENBLAS_NUM_THREADS'], os.environ['MKL_NUM_THREADS'])\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, timeout=120, env=env
    )
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.split() == [given or "1", "1"]


# --------------------------------------------------------------------------- stability

STABILITY_COLUMNS = [
    "time_s",
    "max_real_eig_per_s",
    "energy_min_eig_Nm_per_rad",
    "energy_det_N3m3_per_rad3",
    "damping_min_eig_Nms_per_rad",
    "criteria_equivalent",
    "criteria_agree",
]
#: Energy criterion with Bergmark q = 10 on the small model: certified at every frame.
STABLE_TABLE = (
    '[stability]\nenabled = true\nstiffness = "bergmark"\nq = 10.0\n'
    "geometric = false\nvelocity = false\n"
)
#: The LMI solver keeps the constraint strictly feasible up to its tolerance. [N·m/rad]
LMI_TOL = 1e-6


def test_every_run_reports_stability_measures(tmp_path, capsys, scenario):
    out = tmp_path / "run"
    assert _run(capsys, "run", scenario, "--out", out, "--no-figures")[0] == 0
    assert _header(out / "stability.csv") == STABILITY_COLUMNS
    data = np.loadtxt(out / "stability.csv", delimiter=",", skiprows=1)
    # the default analysis (curve stiffness, all terms) computed directly
    model, motion, ext = build(load_scenario(scenario))
    so = spinestab.static_optimization(model, motion, external_moment_T=ext)
    lin = spinestab.linearize(model, so.frames, so.activation)
    np.testing.assert_allclose(data[:, 1], lin.max_real, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(data[:, 2], lin.energy_min_eigenvalue, rtol=1e-8, atol=1e-9)
    assert set(np.unique(data[:, 5:])) <= {0.0, 1.0}
    assert json.loads((out / "meta.json").read_text())["analysis_stiffness"]["kind"] == "curve"


def test_constrained_run_writes_both_solutions(tmp_path, capsys):
    scenario = write_scenario(tmp_path, SMALL_MOTION + STABLE_TABLE)
    out = tmp_path / "run"
    code, stdout, err = _run(capsys, "run", scenario, "--out", out)
    assert code == 0, err
    assert "stability-constrained optimisation" in stdout
    names = [r[0] for r in small_model_rows()]
    assert {"plain", "coactivation.csv", "stability.csv", "stability_plain.csv"} <= {
        p.name for p in out.iterdir()
    }
    plain_tables = {
        "activation.csv",
        "force_total_N.csv",
        "force_active_N.csv",
        "force_passive_N.csv",
        "joint_load.csv",
    }
    assert {p.name for p in (out / "plain").iterdir()} == plain_tables | {"status.csv"} | {
        n.replace(".csv", ".sto") for n in plain_tables
    }
    assert {p.name for p in (out / "figures").iterdir()} == {
        "kinematics.png",
        "activation.png",
        "force.png",
        "joint_load.png",
        "coactivation.png",
        "stability.png",
    }
    a = np.loadtxt(out / "activation.csv", delimiter=",", skiprows=1)
    a0 = np.loadtxt(out / "plain" / "activation.csv", delimiter=",", skiprows=1)
    co = np.loadtxt(out / "coactivation.csv", delimiter=",", skiprows=1)
    assert _header(out / "coactivation.csv") == ["time_s", *names]
    np.testing.assert_allclose(co[:, 1:], a[:, 1:] - a0[:, 1:], atol=1e-15)
    assert co[:, 1:].max() > 0.01  # the constraint adds activation
    stab = np.loadtxt(out / "stability.csv", delimiter=",", skiprows=1)
    plain = np.loadtxt(out / "stability_plain.csv", delimiter=",", skiprows=1)
    assert _header(out / "stability_plain.csv") == STABILITY_COLUMNS
    assert np.all(stab[:, 2] >= 1.0 - LMI_TOL) and np.any(plain[:, 2] < 1.0)
    status = _rows(out / "status.csv")
    assert {r["status"] for r in status} == {"OPTIMAL"}
    assert all(math.isfinite(float(r["duality_gap"])) for r in status)
    assert {"duality_gap", "best_margin_Nm_per_rad", "plain_status"} <= set(status[0])
    assert {r["plain_status"] for r in status} <= {s.name for s in Status}
    assert all(abs(float(r["residual_flexion_Nm"])) < 1e-6 for r in status)
    meta = json.loads((out / "meta.json").read_text())
    assert meta["constrained"] and meta["feasible"]
    assert (
        meta["stability"]["criterion"] == "energy" and meta["stability"]["margin_unit"] == "N·m/rad"
    )
    assert meta["analysis_stiffness"] == {
        "kind": "bergmark",
        "q": 10.0,
        "geometric": False,
        "velocity": False,
    }


def test_infeasible_constraint_exits_1_and_still_writes(tmp_path, capsys):
    # Curve stiffness with optimal length = upright length: no activation beats gravity
    # near upright, so the energy margin cannot be met.
    scenario = write_scenario(tmp_path, SMALL_MOTION + "[stability]\nenabled = true\n")
    out = tmp_path / "run"
    code, stdout, err = _run(capsys, "run", scenario, "--out", out, "--no-figures")
    assert code == 1
    assert "stability-constrained optimisation" in err and "INFEASIBLE" in err
    assert "best reachable stiffness margin" in err and "not stabilised" in stdout
    bad = [r for r in _rows(out / "status.csv") if r["status"] == "INFEASIBLE"]
    assert bad and all(math.isfinite(float(r["best_margin_Nm_per_rad"])) for r in bad)
    assert all(float(r["best_margin_Nm_per_rad"]) < 1.0 for r in bad)
    meta = json.loads((out / "meta.json").read_text())
    assert meta["feasible"] is False
    assert meta["stability"]["frames_per_status"]["INFEASIBLE"] == len(bad)
    # The plain and the constrained status files speak the same vocabulary, by name.
    plain_bad = [r for r in _rows(out / "plain" / "status.csv") if r["status"] != "OPTIMAL"]
    assert {r["status"] for r in plain_bad} <= {s.name for s in Status}


def test_strict_infeasible_constraint_writes_nothing(tmp_path, capsys):
    scenario = write_scenario(
        tmp_path, SMALL_MOTION + "[optimization]\nstrict = true\n[stability]\nenabled = true\n"
    )
    out = tmp_path / "run"
    code, _, err = _run(capsys, "run", scenario, "--out", out)
    assert code == 1 and "strict run stopped" in err and not out.exists()


def test_margin_unit_mismatch_exits_2(tmp_path, capsys):
    scenario = write_scenario(
        tmp_path, SMALL_MOTION + '[stability]\npreset = "paper"\nmargin_Nm_per_rad = 1.0\n'
    )
    code, _, err = _run(capsys, "run", scenario, "--out", tmp_path / "run")
    assert code == 2
    _assert_one_error_line(err, "give margin_per_s instead")


@needs_bundled
def test_qstudy_command(tmp_path, capsys):
    out = tmp_path / "q"
    code, stdout, err = _run(
        capsys, "qstudy", "--out", out, "--rate-hz", 100, "--q", 4, 10, "--no-figures"
    )
    assert code == 0, err
    assert "q = 10" in stdout and "paper -------" in stdout
    assert (out / "table2.md").is_file() and not (out / "figures").exists()
    rows = _rows(out / "table2.csv")
    assert len(rows) == 2 * 2 * 2 * 7 and {r["q"] for r in rows} == {"4", "10"}
    code, _, err = _run(capsys, "qstudy", "--out", out)
    assert code == 2
    _assert_one_error_line(err, "already exists")
    code, _, err = _run(capsys, "qstudy", "--out", tmp_path / "r", "--q", 0)
    assert code == 2
    _assert_one_error_line(err, "--q: every Bergmark coefficient must be in (0, 1000]")
    code, _, err = _run(capsys, "qstudy", "--out", tmp_path / "r", "--rate-hz", -1)
    assert code == 2
    _assert_one_error_line(err, "--rate-hz: expected a rate in (0, 100000] Hz, got -1.0")


@needs_bundled
def test_bundled_case1_stable_runs(tmp_path, capsys):
    scenario = with_motion_rate(load_scenario("case1-stable"), 100.0)
    path = tmp_path / "case1-stable.toml"
    path.write_text(scenario_to_toml(scenario), encoding="utf-8")
    out = tmp_path / "run"
    code, stdout, err = _run(capsys, "run", path, "--out", out, "--no-figures")
    assert code == 0, err
    co = np.loadtxt(out / "coactivation.csv", delimiter=",", skiprows=1)
    names = _header(out / "coactivation.csv")
    lt = [names.index(n) for n in names if n.startswith("LT")]
    # paper §III: the constraint raises LT activity at the start, not in the second phase
    assert co[0, lt].max() > 0.05 and np.abs(co[co[:, 0] > 0.6][:, lt]).max() < 0.01


# --------------------------------------------------------------------------- forward runs

#: The small motion at 200 Hz (5 ms steps, the 20 ms delay is 4 steps), the reflex, a pulse
#: and a two-gain sweep.
FORWARD_SCENARIO = (
    SMALL_MOTION.replace("rate_hz = 20.0", "rate_hz = 200.0")
    + "[reflex]\nenabled = true\ngain = 100.0\n"
    "[perturbation]\nenabled = true\nmagnitude_Nm = 5.0\n"
    "[sweep]\ngain = [0.0, 100.0]\n"
)
FORWARD_FILES = {
    "kinematics.csv",
    "error.csv",
    "feedback_activation.csv",
    "activation.csv",
    "force_total_N.csv",
    "force_active_N.csv",
    "force_passive_N.csv",
    "joint_load.csv",
    "perturbation.csv",
    "summary.json",
}
FORWARD_UNITS = ("_s", "_deg", "_deg_per_s", "_N", "_Nm")


def test_forward_run_writes_its_files_with_units(tmp_path, capsys):
    scenario = write_scenario(tmp_path, FORWARD_SCENARIO)
    out = tmp_path / "run"
    code, stdout, err = _run(capsys, "run", scenario, "--out", out)
    assert code == 0, err
    assert "forward run: end error" in stdout and "sweep of 2 runs" in stdout
    stos = {n.replace(".csv", ".sto") for n in FORWARD_FILES if n.endswith(".csv")}
    assert {p.name for p in (out / "forward").iterdir()} == FORWARD_FILES | stos | {
        "coordinates.mot"
    }
    names = [r[0] for r in small_model_rows()]
    for name in ("kinematics.csv", "error.csv", "joint_load.csv", "perturbation.csv"):
        header = _header(out / "forward" / name)
        assert header[0] == "time_s" and all(h.endswith(FORWARD_UNITS) for h in header), header
    assert _header(out / "forward" / "kinematics.csv")[1:3] == [
        "flexion_deg",
        "lateral_bend_right_deg",
    ]
    assert "desired_flexion_deg_per_s" in _header(out / "forward" / "kinematics.csv")
    for name in ("feedback_activation.csv", "activation.csv", "force_total_N.csv"):
        assert _header(out / "forward" / name) == ["time_s", *names]
    err_rows = np.loadtxt(out / "forward" / "error.csv", delimiter=",", skiprows=1)
    kin = np.loadtxt(out / "forward" / "kinematics.csv", delimiter=",", skiprows=1)
    header = _header(out / "forward" / "kinematics.csv")
    flex = kin[:, header.index("flexion_deg")] - kin[:, header.index("desired_flexion_deg")]
    np.testing.assert_allclose(err_rows[:, 1], flex, atol=1e-6)
    pert = _rows(out / "forward" / "perturbation.csv")
    assert max(float(r["perturbation_flexion_Nm"]) for r in pert) == pytest.approx(5.0)
    summary = json.loads((out / "forward" / "summary.json").read_text())
    assert {
        "end_position_error_deg",
        "end_velocity_error_deg_per_s",
        "mean_position_error_deg",
        "mean_velocity_error_deg_per_s",
        "peak_feedback_activation",
    } <= set(summary)
    assert summary["feedforward"] == "plain" and summary["gain"] == 100.0
    assert {"fig5_errors.png", "fig6_feedback.png", "forward.png"} <= {
        p.name for p in (out / "figures").iterdir()
    }
    assert json.loads((out / "meta.json").read_text())["forward"]["sweep_runs"] == 2


def test_sweep_table_has_one_labelled_row_per_run(tmp_path, capsys):
    scenario = write_scenario(tmp_path, FORWARD_SCENARIO + "run_files = true\n")
    out = tmp_path / "run"
    assert _run(capsys, "run", scenario, "--out", out, "--no-figures")[0] == 0
    rows = _rows(out / "sweep" / "sweep.csv")
    assert [r["run"] for r in rows] == ["g0", "g100"]
    assert {
        "gain",
        "delay_ms",
        "perturbation_magnitude_Nm",
        "perturbation_onset_s",
        "perturbation_duration_s",
        "end_position_error_deg",
        "end_velocity_error_deg_per_s",
        "mean_position_error_deg",
        "mean_velocity_error_deg_per_s",
        "overshoot_deg",
        "peak_feedback_activation_IL",
        "peak_feedback_activation_RA",
    } <= set(rows[0])
    assert [float(r["gain"]) for r in rows] == [0.0, 100.0]
    assert float(rows[0]["peak_feedback_activation_IL"]) == 0.0
    assert float(rows[1]["peak_feedback_activation_IL"]) > 0.0
    # the sweep row at the run's gain is the forward run
    summary = json.loads((out / "forward" / "summary.json").read_text())
    assert float(rows[1]["end_position_error_deg"]) == pytest.approx(
        summary["end_position_error_deg"], rel=1e-7
    )
    assert {p.name for p in (out / "sweep" / "errors").iterdir()} == {
        "g0.csv",
        "g100.csv",
        "g0.sto",
        "g100.sto",
    }
    header = _header(out / "sweep" / "errors" / "g100.csv")
    assert header[:2] == ["time_s", "error_flexion_deg"] and "feedback_activation_IL" in header


def test_per_run_files_of_a_sweep_only_when_asked_for(tmp_path, capsys):
    scenario = write_scenario(tmp_path, FORWARD_SCENARIO)
    out = tmp_path / "run"
    assert _run(capsys, "run", scenario, "--out", out, "--no-figures")[0] == 0
    assert sorted(p.name for p in (out / "sweep").iterdir()) == ["sweep.csv"]


def test_forward_run_with_an_unknown_group_exits_2(tmp_path, capsys):
    scenario = write_scenario(tmp_path, FORWARD_SCENARIO + "[reflex.groups.XX]\ngain = 1.0\n")
    code, _, err = _run(capsys, "run", scenario, "--out", tmp_path / "run")
    assert code == 2 and "reflex.groups.XX: the model has no group 'XX'" in err
    assert not (tmp_path / "run").exists()


def test_constrained_forward_run_simulates_both_solutions(tmp_path, capsys):
    body = FORWARD_SCENARIO.split("[sweep]")[0] + STABLE_TABLE
    out = tmp_path / "run"
    assert _run(capsys, "run", write_scenario(tmp_path, body), "--out", out, "--no-figures")[0] == 0
    assert FORWARD_FILES <= {p.name for p in (out / "forward" / "plain").iterdir()}
    assert (
        json.loads((out / "forward" / "summary.json").read_text())["feedforward"] == "constrained"
    )
    assert (
        json.loads((out / "forward" / "plain" / "summary.json").read_text())["feedforward"]
        == "plain"
    )
    assert not (out / "sweep").exists()


def test_forward_scenario_reruns_bit_for_bit(tmp_path, capsys):
    out = tmp_path / "a"
    assert (
        _run(
            capsys, "run", write_scenario(tmp_path, FORWARD_SCENARIO), "--out", out, "--no-figures"
        )[0]
        == 0
    )
    again = tmp_path / "b"
    assert _run(capsys, "run", out / "scenario.toml", "--out", again, "--no-figures")[0] == 0
    for name in ("forward/error.csv", "sweep/sweep.csv"):
        assert (out / name).read_text() == (again / name).read_text()


def test_progress_bar_draws_on_change_and_ends_with_a_newline():
    import io as _io

    from spinestab.cli import ProgressBar

    buf = _io.StringIO()
    bar = ProgressBar("sweep", width=10, stream=buf)
    for done in range(201):
        bar(done, 200)
    text = buf.getvalue()
    assert text.count("\r") == 101  # 0 % ... 100 %, one redraw per percent
    assert text.endswith("[##########] 100 %\n")
    assert "[#####     ]  50 %" in text


def test_a_long_phase_is_announced_in_one_line_and_a_short_one_not_at_all():
    import io as _io
    import time as _time

    from spinestab.cli import PhaseReporter
    from spinestab.progress import phase

    buf = _io.StringIO()
    report = PhaseReporter(buf, tty=False, after_s=0.2)
    with phase(report, "quick") as step:
        step(1, 1)
    with phase(report, "writing"):
        _time.sleep(0.5)
    _time.sleep(0.3)  # a closed phase's timer never fires
    assert buf.getvalue() == "  writing ...\n"


def test_a_counted_phase_draws_a_bar_on_a_terminal():
    import io as _io
    import time as _time

    from spinestab.cli import PhaseReporter
    from spinestab.progress import phase

    buf = _io.StringIO()
    with phase(PhaseReporter(buf, tty=True, after_s=0.1), "sweep") as step:
        for done in range(5):
            step(done, 4)
            _time.sleep(0.05)
    assert buf.getvalue().endswith("  sweep [" + "#" * 30 + "] 100 %\n")
    assert "sweep ..." not in buf.getvalue()  # the bar already says it


def test_every_phase_of_a_run_is_reported(tmp_path, capsys, monkeypatch):
    import spinestab.cli as cli_module

    seen = []

    class Recorder:
        def __call__(self, name):
            seen.append(name)

            class _Phase:
                def __call__(self, done, total):
                    pass

                def close(self):
                    seen.append(f"/{name}")

            return _Phase()

    monkeypatch.setattr(cli_module, "PhaseReporter", lambda: Recorder())
    body = SMALL_MOTION + (
        "[reflex]\nenabled = true\ndelay_ms = 100.0\n[sweep]\ngain = [0.0, 100.0]\n"
    )
    code, _, err = _run(capsys, "run", write_scenario(tmp_path, body), "--out", tmp_path / "o")
    assert code == 0, err
    assert seen == [
        "static optimisation",
        "/static optimisation",
        "compiling the forward kernels (once after installation)",
        "/compiling the forward kernels (once after installation)",
        "forward run",
        "/forward run",
        "sweep",
        "/sweep",
        "stability analysis",
        "/stability analysis",
        "writing",
        "figures",
        "/figures",
        "/writing",
    ]
