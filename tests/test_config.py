"""Scenario schema: loading, every validation path, SI conversion, resolved round trip.

The helpers at the top (a small 8-muscle model and a scenario writer) are shared with
``test_cli.py`` and ``test_plot.py``.
"""

from __future__ import annotations

import csv
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from spinestab.conventions import GRAVITY, to_clinical_deg
from spinestab.errors import InputError
from spinestab.forward.engine import IntegratorOptions
from spinestab.io.bundled import bundled_path
from spinestab.io.muscle_table import BUNDLED_MODEL
from spinestab.mechanics.stability import StiffnessModel
from spinestab.scenario.build import build, build_forward
from spinestab.scenario.document import (
    Scenario,
    bundled_scenarios,
    load_scenario,
    parse_scenario,
    scenario_to_toml,
    schema_keys,
    with_motion_rate,
)
from spinestab.scenario.forward import ClinicalDirection
from spinestab.scenario.sections import PostureDeg

# name, group, side, origin in S [m], insertion in T [m], PCSA [cm^2]: flexors in front,
# extensors behind, obliques for axial rotation; left rows mirror right rows (z -> -z).
_RIGHT = [
    ("RA", (0.10, -0.10, 0.04), (0.10, 0.25, 0.04), 10.0),
    ("EO", (0.08, -0.05, 0.12), (0.09, 0.20, 0.03), 8.0),
    ("LT", (-0.06, -0.10, 0.03), (-0.06, 0.25, 0.03), 30.0),
    ("IL", (-0.05, -0.10, 0.07), (-0.05, 0.22, 0.06), 20.0),
]
MODEL_HEADER = [
    "name",
    "group",
    "side",
    "origin_x_m",
    "origin_y_m",
    "origin_z_m",
    "insertion_x_m",
    "insertion_y_m",
    "insertion_z_m",
    "pcsa_cm2",
    "optimal_length_m",
    "passive_slack_length_m",
]


def small_model_rows(pcsa_scale: float = 1.0) -> list[list]:
    """Rows of an 8-muscle model CSV (optimal and slack length = upright length)."""
    rows = []
    for group, o, i, pcsa in _RIGHT:
        for side, sz in (("r", 1.0), ("l", -1.0)):
            o_s = (o[0], o[1], sz * o[2])
            i_s = (i[0], i[1], sz * i[2])
            length = float(np.linalg.norm(np.subtract(i_s, o_s)))
            rows.append(
                [f"{group}_{side}", group, side, *o_s, *i_s, pcsa * pcsa_scale, length, length]
            )
    return rows


def write_model(path: Path, rows=None, header=None) -> Path:
    """Write a muscle CSV (default: the small model) and return its path."""
    with open(path, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(header or MODEL_HEADER)
        w.writerows(small_model_rows() if rows is None else rows)
    return path


SMALL_MOTION = """
[motion]
type = "point_to_point"
target_deg = { flexion = 20.0 }
duration_s = 1.0
rate_hz = 20.0
"""


def write_scenario(
    folder: Path, body: str = SMALL_MOTION, *, name: str = "small", model: str | None = "model.csv"
) -> Path:
    """Write ``folder/<name>.toml`` (and the small model as ``folder/model.csv``)."""
    if model == "model.csv" and not (folder / "model.csv").exists():
        write_model(folder / "model.csv")
    tail = f'\n[model]\nfile = "{model}"\n' if model else ""
    path = folder / f"{name}.toml"
    path.write_text(f'name = "{name}"\n' + body + tail, encoding="utf-8")
    return path


def _load(tmp_path: Path, body: str, **kw) -> Scenario:
    return load_scenario(write_scenario(tmp_path, body, **kw))


needs_bundled = pytest.mark.skipif(
    not bundled_path(BUNDLED_MODEL).is_file(), reason="bundled muscle table not present"
)


# --------------------------------------------------------------------------- loading


def test_defaults_filled_from_core_dataclasses(tmp_path):
    s = _load(tmp_path, SMALL_MOTION)
    assert s.name == "small" and s.description == ""
    assert s.trunk.weight_N == 350.0 and s.trunk.com_m == (0.0, 0.35, 0.0)
    assert (
        s.trunk.inertia_kgm2.lateral_bend,
        s.trunk.inertia_kgm2.axial_rotation,
        s.trunk.inertia_kgm2.flexion,
    ) == (5.5, 0.3, 5.3)
    assert s.muscle.specific_tension_MPa == 0.55 and s.muscle.flen == 1.4
    assert s.motion.start_deg == PostureDeg()
    assert s.motion.target_deg.lateral_bend_right == 0.0  # missing component -> 0
    assert s.motion.hold_before_s == 0.0 and s.optimization.strict is False
    assert s.model.file == (tmp_path / "model.csv").resolve()  # relative -> scenario folder


def test_name_defaults_to_file_stem(tmp_path):
    write_model(tmp_path / "model.csv")
    path = tmp_path / "my-run.toml"
    path.write_text('[model]\nfile = "model.csv"\n' + SMALL_MOTION)
    assert load_scenario(path).name == "my-run"


def test_bundled_scenarios_load():
    assert {"case1", "case1-stable", "combined3d"} <= set(bundled_scenarios())
    case1 = load_scenario("case1")
    assert case1.model.file is None
    assert case1.motion.target_deg.flexion == 60.0 and case1.motion.duration_s == 1.0
    assert case1.motion.rate_hz == 1000.0 and case1.external.moment_Nm.flexion == 0.0
    combined = load_scenario("combined3d").motion.target_deg
    assert (combined.flexion, combined.lateral_bend_right, combined.axial_rotation_left) == (
        40.0,
        15.0,
        20.0,
    )


# --------------------------------------------------------------------------- validation

BAD_SCENARIOS = [
    # (label, body replacing the motion table, match)
    (
        "unknown top-level key",
        'colour = "red"\n' + SMALL_MOTION,
        r"top level: unknown key\(s\) 'colour'; allowed keys: name, description, model, trunk, "
        r"muscle, motion, external, optimization, stability, analysis, reflex, perturbation, "
        r"simulation, sweep, subject, load, study$",
    ),
    (
        "unknown trunk key",
        "[trunk]\nmass_kg = 30\n" + SMALL_MOTION,
        r"\[trunk\]: unknown key\(s\) 'mass_kg'; allowed keys: weight_N, com_m, inertia_kgm2, "
        r"inertia_matrix_kgm2",
    ),
    (
        "unknown motion key",
        SMALL_MOTION + "peak_deg = 3.0\n",
        r"\[motion\]: unknown key\(s\) 'peak_deg'; allowed keys: type, start_deg, target_deg, "
        r"duration_s, rate_hz, hold_before_s, hold_after_s",
    ),
    (
        "unknown angle name",
        SMALL_MOTION.replace("flexion = 20.0", "extension = 20.0"),
        r"\[motion.target_deg\]: unknown key\(s\) 'extension'; allowed keys: flexion, "
        r"lateral_bend_right, axial_rotation_left",
    ),
    (
        "unknown inertia name",
        "[trunk]\ninertia_kgm2 = { x = 1.0 }\n" + SMALL_MOTION,
        r"\[trunk.inertia_kgm2\]: unknown key\(s\) 'x'; allowed keys: lateral_bend, "
        r"axial_rotation, flexion",
    ),
    (
        "unknown samples key",
        '[motion]\ntype = "samples"\nfile = "model.csv"\nrate = 5\n',
        r"\[motion\]: unknown key\(s\) 'rate'; allowed keys: type, file, rate_hz, smoothing",
    ),
    (
        "string for number",
        SMALL_MOTION.replace("duration_s = 1.0", 'duration_s = "1.0"'),
        r"motion.duration_s: expected a number \[s\], got string '1.0'",
    ),
    (
        "boolean for number",
        SMALL_MOTION.replace("rate_hz = 20.0", "rate_hz = true"),
        r"motion.rate_hz: expected a number \[Hz\], got boolean True",
    ),
    (
        "number for boolean",
        SMALL_MOTION + "[optimization]\nstrict = 1\n",
        r"optimization.strict: expected true or false, got integer 1",
    ),
    (
        "number for string",
        "description = 3\n" + SMALL_MOTION,
        r"description: expected a string, got integer 3",
    ),
    (
        "table expected",
        SMALL_MOTION.replace("target_deg = { flexion = 20.0 }", "target_deg = 20.0"),
        r"motion.target_deg: expected a table, got float 20.0",
    ),
    (
        "short vector",
        "[trunk]\ncom_m = [0.0, 0.35]\n" + SMALL_MOTION,
        r"trunk.com_m: expected an array of 3 numbers \[m\]",
    ),
    (
        "non-numeric vector entry",
        '[trunk]\ncom_m = [0.0, "a", 0.0]\n' + SMALL_MOTION,
        r"trunk.com_m\[1\]: expected a number",
    ),
    (
        "infinite value",
        "[trunk]\nweight_N = inf\n" + SMALL_MOTION,
        r"trunk.weight_N: expected a finite number, got inf",
    ),
    (
        "negative duration",
        SMALL_MOTION.replace("duration_s = 1.0", "duration_s = -1.0"),
        r"motion.duration_s = -1.0 s is outside the allowed range > 0",
    ),
    (
        "zero duration",
        SMALL_MOTION.replace("duration_s = 1.0", "duration_s = 0"),
        r"motion.duration_s = 0.0 s is outside the allowed range > 0",
    ),
    (
        "zero rate",
        SMALL_MOTION.replace("rate_hz = 20.0", "rate_hz = 0"),
        r"motion.rate_hz = 0.0 Hz is outside the allowed range \(0, 100000\]",
    ),
    (
        "rate too high",
        SMALL_MOTION.replace("rate_hz = 20.0", "rate_hz = 2e5"),
        r"motion.rate_hz = 200000.0 Hz is outside the allowed range \(0, 100000\]",
    ),
    (
        "negative hold",
        SMALL_MOTION + "hold_after_s = -0.1\n",
        r"motion.hold_after_s = -0.1 s is outside the allowed range >= 0",
    ),
    (
        "too many frames",
        SMALL_MOTION.replace("rate_hz = 20.0", "rate_hz = 100000.0").replace(
            "duration_s = 1.0", "duration_s = 10.0"
        ),
        r"motion: 1000001 frames exceed the limit of 200001",
    ),
    (
        "zero weight",
        "[trunk]\nweight_N = 0.0\n" + SMALL_MOTION,
        r"trunk.weight_N = 0.0 N is outside the allowed range > 0",
    ),
    (
        "flen at 1",
        "[muscle]\nflen = 1.0\n" + SMALL_MOTION,
        r"muscle.flen = 1.0 is outside the allowed range > 1",
    ),
    (
        "negative tension",
        "[muscle]\nspecific_tension_MPa = -0.5\n" + SMALL_MOTION,
        r"muscle.specific_tension_MPa = -0.5 MPa is outside the allowed range \(0, 10\]",
    ),
    (
        "negative principal inertia",
        "[trunk]\ninertia_kgm2 = { flexion = -5.3 }\n" + SMALL_MOTION,
        r"trunk.inertia_kgm2.flexion = -5.3 kg m\^2 is outside the allowed range > 0",
    ),
    (
        "both inertia forms",
        "[trunk]\ninertia_kgm2 = { flexion = 5.3 }\n"
        "inertia_matrix_kgm2 = [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]]\n" + SMALL_MOTION,
        r"trunk: give inertia_kgm2 or inertia_matrix_kgm2, not both",
    ),
    (
        "indefinite inertia",
        "[trunk]\ninertia_matrix_kgm2 = [[1.0, 2.0, 0], [2.0, 1.0, 0], "
        "[0, 0, 1.0]]\n" + SMALL_MOTION,
        r"trunk.inertia_matrix_kgm2 = .* must be symmetric positive definite",
    ),
    (
        "unreachable flexion",
        SMALL_MOTION.replace("flexion = 20.0", "flexion = 120.0"),
        r"motion.target_deg.flexion = 120.0 deg is outside the allowed range \[-30, 90\]; the "
        r"posture cannot be reached",
    ),
    (
        "unreachable extension start",
        SMALL_MOTION + "start_deg = { flexion = -31.0 }\n",
        r"motion.start_deg.flexion = -31.0 deg is outside the allowed range \[-30, 90\]",
    ),
    (
        "unreachable bending",
        SMALL_MOTION.replace("flexion = 20.0", "lateral_bend_right = -50"),
        r"motion.target_deg.lateral_bend_right = -50.0 deg is outside the allowed range "
        r"\[-45, 45\]",
    ),
    (
        "unreachable rotation",
        SMALL_MOTION.replace("flexion = 20.0", "axial_rotation_left = 46"),
        r"motion.target_deg.axial_rotation_left = 46.0 deg is outside the allowed range "
        r"\[-45, 45\]",
    ),
    ("missing motion", "", r"motion: missing required table"),
    (
        "missing target",
        SMALL_MOTION.replace("target_deg = { flexion = 20.0 }\n", ""),
        r"motion.target_deg: missing required table",
    ),
    (
        "missing duration",
        SMALL_MOTION.replace("duration_s = 1.0\n", ""),
        r"motion.duration_s: missing required key",
    ),
    (
        "missing motion type",
        SMALL_MOTION.replace('type = "point_to_point"\n', ""),
        r"motion.type: missing; allowed types: 'point_to_point', 'samples'",
    ),
    (
        "unknown motion type",
        SMALL_MOTION.replace('"point_to_point"', '"sinusoid"'),
        r"motion.type = 'sinusoid': allowed types: 'point_to_point', 'samples'",
    ),
    ("missing samples file", '[motion]\ntype = "samples"\n', r"motion.file: missing required key"),
    (
        "negative smoothing",
        '[motion]\ntype = "samples"\nfile = "model.csv"\nsmoothing = -1.0\n',
        r"motion.smoothing = -1.0 rad\^2 s\^3 is outside the allowed range >= 0",
    ),
    ("unsafe name", SMALL_MOTION, r"name = '../x': use letters, digits"),
    ("TOML syntax", "[motion\n", r"not valid TOML"),
]


@pytest.mark.parametrize("label, body, match", BAD_SCENARIOS, ids=[b[0] for b in BAD_SCENARIOS])
def test_bad_scenario_is_rejected(tmp_path, label, body, match):
    write_model(tmp_path / "model.csv")
    path = tmp_path / "bad.toml"
    name = '"../x"' if label == "unsafe name" else '"bad"'
    path.write_text(f'name = {name}\n{body}\n[model]\nfile = "model.csv"\n')
    with pytest.raises(InputError, match=match):
        load_scenario(path)


def test_error_names_the_file(tmp_path):
    path = write_scenario(tmp_path, SMALL_MOTION.replace("rate_hz = 20.0", "rate_hz = 0"))
    with pytest.raises(InputError, match=rf"^{str(path)}: motion.rate_hz"):
        load_scenario(path)


def test_missing_model_file(tmp_path):
    path = write_scenario(tmp_path, SMALL_MOTION, model="nowhere.csv")
    with pytest.raises(InputError, match=r"model.file = 'nowhere.csv': no such file .*nowhere.csv"):
        load_scenario(path)


def test_unknown_scenario_name_lists_bundled():
    with pytest.raises(InputError, match=r"no scenario file 'nope' \(bundled scenarios: .*case1"):
        load_scenario("nope")


def test_muscle_of_zero_length_along_the_motion(tmp_path):
    # Origin placed where the insertion passes at 10 deg flexion: the path length reaches 0
    # at the motion's mid frame.
    insertion = np.array([0.0, 0.1, 0.05])
    c, s = math.cos(math.radians(-10.0)), math.sin(math.radians(-10.0))
    origin = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ insertion
    rows = small_model_rows() + [["bad", "XX", "r", *origin, *insertion, 1.0, 0.02, 0.02]]
    write_model(tmp_path / "model.csv", rows)
    scenario = load_scenario(write_scenario(tmp_path))
    with pytest.raises(InputError, match=r"muscle 'bad' has length .* at t = 0.5 s; every muscle"):
        build(scenario)


# --------------------------------------------------------------------------- samples


def _write_samples(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


def _sample_rows(n=21, peak=20.0) -> str:
    t = np.linspace(0.0, 1.0, n)
    lines = ["time_s,flexion_deg,axial_rotation_left_deg"]
    lines += [f"{float(ti)!r},{float(peak * ti**2 * (3 - 2 * ti))!r},0.0" for ti in t]
    return "\n".join(lines) + "\n"


def test_samples_motion_builds(tmp_path):
    _write_samples(tmp_path / "angles.csv", _sample_rows())
    s = _load(tmp_path, '[motion]\ntype = "samples"\nfile = "angles.csv"\nrate_hz = 50.0\n')
    model, motion, _ = build(s)
    assert motion.n_frames == 51
    np.testing.assert_allclose(to_clinical_deg(motion.q)[-1, 0], 20.0, atol=0.5)
    np.testing.assert_array_equal(motion.q[:, 1], 0.0)  # missing column -> 0
    text = scenario_to_toml(s)
    assert f'file = "{(tmp_path / "angles.csv").resolve()}"' in text and "smoothing" not in text


@pytest.mark.parametrize(
    "text, match",
    [
        ("t,flexion_deg\n0,0\n", r"header \['t', 'flexion_deg'\] must be time_s plus any of"),
        ("time_s,flexion_deg\n0,zero\n", r"line 2, column 'flexion_deg': 'zero' is not a number"),
        ("time_s,flexion_deg\n0,nan\n", r"line 2, column 'flexion_deg': 'nan' is not finite"),
        ("time_s,flexion_deg\n0,1,2\n", r"line 2: expected 2 fields, got 3"),
        (
            "time_s,flexion_deg\n0,0\n1,1\n0.5,1\n1.5,2\n2,3\n",
            r"line 4: time_s = 0.5 does not increase \(previous 1.0\)",
        ),
        ("time_s,flexion_deg\n0,0\n1,1\n", r"motion.file .*at least 5 samples"),
    ],
)
def test_bad_samples_file(tmp_path, text, match):
    _write_samples(tmp_path / "angles.csv", text)
    s = _load(tmp_path, '[motion]\ntype = "samples"\nfile = "angles.csv"\n')
    with pytest.raises(InputError, match=match):
        build(s)


def test_samples_outside_valid_range(tmp_path):
    _write_samples(tmp_path / "angles.csv", _sample_rows(peak=100.0))
    s = _load(tmp_path, '[motion]\ntype = "samples"\nfile = "angles.csv"\n')
    with pytest.raises(
        InputError,
        match=r"motion: at t = .* s flexion = .* deg is outside the "
        r"model's valid range \[-30, 90\] deg; the motion cannot "
        r"be reached",
    ):
        build(s)


# --------------------------------------------------------------------------- SI conversion


def test_build_converts_to_si_with_clinical_signs(tmp_path):
    body = (
        SMALL_MOTION
        + """
[trunk]
weight_N = 400.0
inertia_kgm2 = { lateral_bend = 1.0, axial_rotation = 2.0, flexion = 3.0 }
[muscle]
specific_tension_MPa = 0.5
[external]
moment_Nm = { flexion = 10.0, lateral_bend_right = 5.0, axial_rotation_left = 3.0 }
"""
    )
    model, motion, ext = build(_load(tmp_path, body))
    assert model.body.mass == 400.0 / GRAVITY
    np.testing.assert_array_equal(model.body.inertia_T, np.diag([1.0, 2.0, 3.0]))
    assert model.params.specific_tension == 0.5e6
    # T components (X, Y, Z) = (right bend, left rotation, -flexion)
    np.testing.assert_array_equal(ext, [5.0, 3.0, -10.0])
    # flexion is negative q0 (extension positive about Z)
    np.testing.assert_allclose(motion.q[-1], [-math.radians(20.0), 0.0, 0.0], rtol=0, atol=1e-15)
    assert motion.n_frames == 21 and motion.time[-1] == pytest.approx(1.0)


def test_full_inertia_matrix(tmp_path):
    body = "[trunk]\ninertia_matrix_kgm2 = [[5.0, 0.1, 0.0], [0.1, 0.4, 0.0], [0.0, 0.0, 5.0]]\n"
    s = _load(tmp_path, body + SMALL_MOTION)
    assert s.trunk.inertia_kgm2 is None
    model, _, _ = build(s)
    np.testing.assert_array_equal(model.body.inertia_T[0], [5.0, 0.1, 0.0])
    assert "inertia_kgm2" not in scenario_to_toml(s).replace("inertia_matrix_kgm2", "")


# --------------------------------------------------------------------------- round trip


def test_resolved_toml_round_trips(tmp_path):
    body = (
        SMALL_MOTION
        + """
hold_before_s = 0.1
start_deg = { flexion = -5.0, lateral_bend_right = 1e-5, axial_rotation_left = 0.1 }
[external]
moment_Nm = { flexion = 0.30000000000000004 }
"""
    )
    s = _load(tmp_path, 'description = "quote \\" and\\ttab"\n' + body)
    text = scenario_to_toml(s)
    data = tomllib.loads(text)
    assert data["model"]["file"] == str((tmp_path / "model.csv").resolve())
    assert data["muscle"]["af"] == 0.25 and data["motion"]["rate_hz"] == 20.0
    again = parse_scenario(data, base_dir="/")
    assert again == s
    assert scenario_to_toml(again) == text


def test_resolved_bundled_scenario_omits_model_file():
    s = load_scenario("case1")
    text = scenario_to_toml(s)
    assert "file =" not in text
    assert parse_scenario(tomllib.loads(text), base_dir="/") == s


@needs_bundled
def test_bundled_scenarios_build():
    for name in ("case1", "combined3d"):
        model, motion, ext = build(load_scenario(name))
        assert model.n_muscles == 48 and motion.n_frames > 1000
        np.testing.assert_array_equal(ext, 0.0)


def test_every_key_is_documented():
    doc = (Path(__file__).parents[1] / "docs" / "scenario.md").read_text(encoding="utf-8")
    for key in schema_keys():
        leaf = key["path"].split(".")[-1]
        assert f"`{leaf}`" in doc or f"`[{key['path']}]`" in doc, (
            f"{key['path']} is not in docs/scenario.md"
        )
    assert '`type = "samples"`' in doc and '`type = "point_to_point"`' in doc


# --------------------------------------------------------------------------- stability


def _stability(tmp_path: Path, table: str) -> Scenario:
    return _load(tmp_path, SMALL_MOTION + table)


def test_stability_defaults_off_with_core_defaults(tmp_path):
    s = _load(tmp_path, SMALL_MOTION)
    st = s.stability
    assert st.enabled is False and st.preset is None
    assert (st.criterion, st.margin_Nm_per_rad, st.margin_per_s) == ("energy", 1.0, None)
    assert st.damping_margin_Nms_per_rad == 1e-3 and st.stiffness == "curve" and st.q is None
    assert st.geometric is True and st.velocity is True
    c = st.constraint()
    assert (c.criterion, c.margin, c.damping_margin) == ("energy", 1.0, 1e-3)
    assert c.stiffness == StiffnessModel()
    # analysis without the constraint: curve stiffness, all terms
    assert s.analysis.stiffness_model() == StiffnessModel()


def test_paper_preset_and_explicit_overrides(tmp_path):
    s = _stability(
        tmp_path, '[stability]\nenabled = true\npreset = "paper"\nstiffness = "bergmark"\nq = 6.0\n'
    )
    c = s.stability.constraint()
    assert (c.criterion, c.margin) == ("eigenvalue", 0.0)
    assert c.stiffness == StiffnessModel.paper("bergmark", 6.0)
    # the analysis follows the enabled constraint
    assert s.analysis.stiffness_model() == c.stiffness
    s = _stability(
        tmp_path, '[stability]\npreset = "paper"\ngeometric = true\nmargin_per_s = 0.1\n'
    )
    assert s.stability.geometric is True and s.stability.velocity is False
    assert s.stability.margin == 0.1
    s = _stability(
        tmp_path, '[stability]\npreset = "paper"\ncriterion = "energy"\nmargin_Nm_per_rad = 5.0\n'
    )
    assert (s.stability.criterion, s.stability.margin, s.stability.margin_per_s) == (
        "energy",
        5.0,
        None,
    )


def test_damping_margin_false_means_none_and_round_trips(tmp_path):
    s = _stability(tmp_path, "[stability]\ndamping_margin_Nms_per_rad = false\n")
    assert s.stability.constraint().damping_margin is None
    text = scenario_to_toml(s)
    assert "damping_margin_Nms_per_rad = false" in text
    assert parse_scenario(tomllib.loads(text), base_dir="/") == s


def test_analysis_overrides_and_inherits(tmp_path):
    s = _stability(
        tmp_path,
        '[stability]\nenabled = true\nstiffness = "bergmark"\nq = 4.0\n'
        "[analysis]\ngeometric = false\n",
    )
    assert s.analysis.stiffness_model() == StiffnessModel(kind="bergmark", q=4.0, geometric=False)
    # a disabled constraint is not inherited
    s = _stability(
        tmp_path,
        '[stability]\nstiffness = "bergmark"\nq = 4.0\n[analysis]\nstiffness = "bergmark"\n',
    )
    assert s.analysis.stiffness_model() == StiffnessModel(kind="bergmark", q=10.0)


def test_stability_scenario_round_trips(tmp_path):
    s = _stability(
        tmp_path,
        '[stability]\nenabled = true\npreset = "paper"\nstiffness = "bergmark"\n'
        '[analysis]\nstiffness = "curve"\n',
    )
    text = scenario_to_toml(s)
    data = tomllib.loads(text)
    assert data["stability"]["margin_per_s"] == 0.0 and "margin_Nm_per_rad" not in data["stability"]
    assert "q" not in data["analysis"] and data["analysis"]["geometric"] is False
    again = parse_scenario(data, base_dir="/")
    assert again == s and scenario_to_toml(again) == text


BAD_STABILITY = [
    (
        "energy margin with the eigenvalue criterion",
        '[stability]\ncriterion = "eigenvalue"\nmargin_Nm_per_rad = 1.0\n',
        r"stability.margin_Nm_per_rad: this is the margin of the energy criterion \[N·m/rad\], but "
        r"criterion = 'eigenvalue'; give margin_per_s instead",
    ),
    (
        "energy margin with the paper preset",
        '[stability]\npreset = "paper"\nmargin_Nm_per_rad = 1.0\n',
        r"criterion = 'eigenvalue' \(from preset 'paper'\); give margin_per_s",
    ),
    (
        "eigenvalue margin with the default criterion",
        "[stability]\nmargin_per_s = 0.5\n",
        r"stability.margin_per_s: this is the margin of the eigenvalue criterion \[1/s\], but "
        r"criterion = 'energy' \(the default\); give margin_Nm_per_rad",
    ),
    (
        "unknown criterion",
        '[stability]\ncriterion = "lyapunov"\n',
        r"stability.criterion = 'lyapunov': allowed values: 'energy', 'eigenvalue'",
    ),
    (
        "unknown preset",
        '[stability]\npreset = "strict"\n',
        r"stability.preset = 'strict': allowed values: 'paper'",
    ),
    (
        "unknown stiffness",
        '[stability]\nstiffness = "hill"\n',
        r"stability.stiffness = 'hill': allowed values: 'curve', 'bergmark'",
    ),
    (
        "q with curve stiffness",
        "[stability]\nq = 4.0\n",
        r"stability.q = 4.0: q is the Bergmark coefficient .* only with stiffness = 'bergmark'",
    ),
    (
        "q not positive",
        '[stability]\nstiffness = "bergmark"\nq = 0.0\n',
        r"stability.q = 0.0 is outside the allowed range \(0, 1000\]; published values are 1-50",
    ),
    (
        "negative damping margin",
        "[stability]\ndamping_margin_Nms_per_rad = -1.0\n",
        r"stability.damping_margin_Nms_per_rad = -1.0 N·m·s/rad is outside the allowed range >= 0",
    ),
    (
        "true damping margin",
        "[stability]\ndamping_margin_Nms_per_rad = true\n",
        r"stability.damping_margin_Nms_per_rad: expected a number \[N·m·s/rad\] or false, got true",
    ),
    (
        "string for enabled",
        '[stability]\nenabled = "yes"\n',
        r"stability.enabled: expected true or false",
    ),
    (
        "unknown stability key",
        "[stability]\nmargin = 1.0\n",
        r"\[stability\]: unknown key\(s\) 'margin'; allowed keys: enabled, preset, criterion, "
        r"margin_Nm_per_rad, margin_per_s, damping_margin_Nms_per_rad, stiffness, q, geometric, "
        r"velocity",
    ),
    (
        "analysis q with inherited curve stiffness",
        "[analysis]\nq = 4.0\n",
        r"analysis.q = 4.0: q is the Bergmark coefficient .* \(got stiffness = 'curve'\)",
    ),
    (
        "unknown analysis key",
        "[analysis]\nenabled = true\n",
        r"\[analysis\]: unknown key\(s\) 'enabled'; allowed keys: stiffness, q, geometric, "
        r"velocity",
    ),
]


@pytest.mark.parametrize("label, table, match", BAD_STABILITY, ids=[b[0] for b in BAD_STABILITY])
def test_bad_stability_table_is_rejected(tmp_path, label, table, match):
    with pytest.raises(InputError, match=match):
        _stability(tmp_path, table)


def test_bundled_case1_stable():
    s = load_scenario("case1-stable")
    assert s.stability.enabled and s.stability.preset == "paper"
    c = s.stability.constraint()
    assert (c.criterion, c.margin, c.damping_margin) == ("eigenvalue", 0.0, 1e-3)
    assert c.stiffness == StiffnessModel.paper("bergmark", 10.0)
    assert s.motion == load_scenario("case1").motion


def test_with_motion_rate(tmp_path):
    s = with_motion_rate(load_scenario("case1"), 100.0)
    assert s.motion.rate_hz == 100.0
    with pytest.raises(InputError, match=r"motion.rate_hz = 0.0 Hz is outside the allowed range"):
        with_motion_rate(s, 0.0)


# --------------------------------------------------------------------------- feedback

#: The small motion at 200 Hz: a 5 ms step, so that the 20 ms delay is 4 steps.
FORWARD_MOTION = SMALL_MOTION.replace("rate_hz = 20.0", "rate_hz = 200.0")


def test_feedback_tables_default_off(tmp_path):
    s = _load(tmp_path, SMALL_MOTION)
    assert not s.forward_enabled and not s.sweep.active
    assert (s.reflex.enabled, s.reflex.gain, s.reflex.delay_ms) == (False, 300.0, 20.0)
    assert s.reflex.activation_per_rate == 0.25 and s.reflex.groups == {} and s.reflex.muscles == {}
    p = s.perturbation
    assert (p.enabled, p.magnitude_Nm, p.onset_s, p.duration_s) == (False, 30.0, 0.15, 0.07)
    assert p.direction == ClinicalDirection(flexion=1.0)
    assert (p.frame, p.shape) == ("body", "rectangular")
    assert (s.simulation.substeps, s.simulation.interpolation) == (1, "linear")
    model, motion, _ = build(s)
    assert build_forward(s, model, motion) is None


def test_build_forward_converts_to_si(tmp_path):
    s = _load(
        tmp_path,
        FORWARD_MOTION + "[reflex]\nenabled = true\ngain = 200\ndelay_ms = 25.0\n"
        "groups = { IL = { gain = 400.0 } }\n[reflex.muscles.LT_r]\ndelay_ms = 30.0\n"
        "[perturbation]\nenabled = true\nmagnitude_Nm = 10\n"
        'direction = { lateral_bend_right = -2.0 }\nframe = "pelvis"\n'
        '[simulation]\nsubsteps = 2\ninterpolation = "zoh"\n',
    )
    assert s.forward_enabled
    model, motion, _ = build(s)
    f = build_forward(s, model, motion)
    names = model.muscles.names
    gain = dict(zip(names, f.reflex.gain))
    delay = dict(zip(names, f.reflex.delay))
    assert gain["IL_r"] == gain["IL_l"] == 400.0 and gain["RA_r"] == 200.0
    assert delay["LT_r"] == pytest.approx(0.030) and delay["LT_l"] == pytest.approx(0.025)
    # clinical right bending is +X of the frame; -2 normalises to -1
    np.testing.assert_allclose(f.perturbation.direction, [-1.0, 0.0, 0.0])
    assert (f.perturbation.magnitude, f.perturbation.frame) == (10.0, "pelvis")
    assert (f.options, f.sweep) == (IntegratorOptions(substeps=2, interpolation="zoh"), None)


def test_flexion_direction_is_minus_z(tmp_path):
    s = _load(tmp_path, FORWARD_MOTION + "[perturbation]\nenabled = true\n")
    np.testing.assert_allclose(s.perturbation.perturbation().direction, [0.0, 0.0, -1.0])


def test_sweep_keeps_the_ratio_of_gain_overrides(tmp_path):
    s = _load(
        tmp_path,
        FORWARD_MOTION + "[reflex]\nenabled = true\ngain = 200\n"
        "groups = { IL = { gain = 400.0 } }\n[sweep]\ngain = [0, 100]\ndelay_ms = [20, 40]\n",
    )
    model, motion, _ = build(s)
    spec = build_forward(s, model, motion).sweep
    assert spec.gain == (0.0, 100.0) and spec.delay == pytest.approx([0.02, 0.04])
    pattern = dict(zip(model.muscles.names, spec.reflex.gain))
    assert pattern["IL_r"] == 2.0 and pattern["RA_r"] == 1.0
    # perturbation disabled: magnitude 0 unless swept
    assert spec.perturbation_magnitude == (0.0,) and spec.grid is True


def test_feedback_tables_round_trip(tmp_path):
    s = _load(
        tmp_path,
        FORWARD_MOTION + "[reflex]\nenabled = true\n"
        'muscles = { "IL_r" = { gain = 5.0 } }\n[perturbation]\nenabled = true\n'
        'shape = "half_sine"\n[simulation]\nsubsteps = 3\n'
        "[sweep]\nperturbation_magnitude_Nm = [10, 20]\ngain = [1, 2]\ngrid = false\n",
    )
    text = scenario_to_toml(s)
    assert "muscles = { IL_r = { gain = 5.0 } }" in text and "substeps = 3" in text
    assert parse_scenario(tomllib.loads(text), base_dir="/") == s


BAD_FEEDBACK = [
    (
        "unknown reflex key",
        "[reflex]\ndelay = 0.02\n",
        r"\[reflex\]: unknown key\(s\) 'delay'; allowed keys: enabled, gain, activation_per_rate, "
        r"delay_ms, continuous, groups, muscles$",
    ),
    (
        "negative gain",
        "[reflex]\ngain = -1\n",
        r"reflex.gain = -1.0 is outside the allowed range >= 0",
    ),
    (
        "zero delay",
        "[reflex]\ndelay_ms = 0\n",
        r"reflex.delay_ms = 0.0 ms is outside the allowed range > 0",
    ),
    (
        "unknown override key",
        "[reflex]\ngroups = { IL = { tau = 1 } }\n",
        r"\[reflex.groups.IL\]: unknown key\(s\) 'tau'; allowed keys: gain, "
        r"activation_per_rate, delay_ms",
    ),
    (
        "override not a table",
        "[reflex]\ngroups = { IL = 3 }\n",
        r"reflex.groups.IL: expected a table, got integer 3",
    ),
    (
        "overrides not a table",
        "[reflex]\nmuscles = 3\n",
        r"reflex.muscles: expected a table of names, got integer 3",
    ),
    (
        "unknown perturbation key",
        "[perturbation]\nmagnitude = 30\n",
        r"\[perturbation\]: unknown key\(s\) 'magnitude'; allowed keys: enabled, magnitude_Nm, "
        r"direction, frame, onset_s, duration_s, shape$",
    ),
    (
        "zero direction",
        "[perturbation]\ndirection = { flexion = 0 }\n",
        r"perturbation.direction: every component is 0",
    ),
    (
        "unknown direction name",
        "[perturbation]\ndirection = { extension = 1 }\n",
        r"\[perturbation.direction\]: unknown key\(s\) 'extension'",
    ),
    (
        "unknown frame",
        '[perturbation]\nframe = "world"\n',
        r"perturbation.frame = 'world': allowed values: 'body', 'pelvis'",
    ),
    (
        "unknown shape",
        '[perturbation]\nshape = "step"\n',
        r"perturbation.shape = 'step': allowed values: 'rectangular', 'half_sine'",
    ),
    (
        "zero duration",
        "[perturbation]\nduration_s = 0\n",
        r"perturbation.duration_s = 0.0 s is outside the allowed range > 0",
    ),
    (
        "negative magnitude",
        "[perturbation]\nmagnitude_Nm = -3\n",
        r"perturbation.magnitude_Nm = -3.0 N·m is outside the allowed range >= 0",
    ),
    (
        "zero substeps",
        "[simulation]\nsubsteps = 0\n",
        r"simulation.substeps = 0 is outside the allowed range \[1, 1000\]",
    ),
    (
        "float substeps",
        "[simulation]\nsubsteps = 1.5\n",
        r"simulation.substeps: expected an integer, got float 1.5",
    ),
    (
        "unknown interpolation",
        '[simulation]\ninterpolation = "cubic"\n',
        r"simulation.interpolation = 'cubic': allowed values: 'linear', 'zoh'",
    ),
    (
        "sweep value not a list",
        "[sweep]\ngain = 300\n",
        r"sweep.gain: expected a non-empty array of numbers, got integer 300",
    ),
    ("empty sweep list", "[sweep]\ngain = []\n", r"sweep.gain: expected a non-empty array"),
    (
        "negative swept gain",
        "[sweep]\ngain = [0, -100]\n",
        r"sweep.gain\[1\] = -100.0 is outside the allowed range >= 0",
    ),
    (
        "swept delay in ms",
        "[sweep]\ndelay_ms = [0.0]\n",
        r"sweep.delay_ms\[0\] = 0.0 ms is outside the allowed range > 0",
    ),
    (
        "zip of unequal lists",
        "[sweep]\ngain = [1, 2]\ndelay_ms = [10, 20, 30]\ngrid = false\n",
        r"sweep: with grid = false every list needs the same length",
    ),
    (
        "too many runs",
        "[sweep]\ngain = ["
        + ", ".join(["1"] * 40)
        + "]\ndelay_ms = ["
        + ", ".join(["20"] * 40)
        + "]\n",
        r"sweep: 1600 runs exceed the limit of 1000",
    ),
    (
        "unknown sweep key",
        "[sweep]\ngains = [1]\n",
        r"\[sweep\]: unknown key\(s\) 'gains'; allowed keys: gain, delay_ms, "
        r"perturbation_magnitude_Nm, perturbation_onset_s, perturbation_duration_s, grid, "
        r"run_files$",
    ),
]


@pytest.mark.parametrize("label, table, match", BAD_FEEDBACK, ids=[b[0] for b in BAD_FEEDBACK])
def test_bad_feedback_table_is_rejected(tmp_path, label, table, match):
    with pytest.raises(InputError, match=match):
        _load(tmp_path, FORWARD_MOTION + table)


BAD_FORWARD_BUILD = [
    (
        "unknown group",
        "[reflex]\nenabled = true\ngroups = { XX = { gain = 1 } }\n",
        r"reflex.groups.XX: the model has no group 'XX'; groups: RA, EO, LT, IL",
    ),
    (
        "unknown muscle",
        "[reflex]\nenabled = true\nmuscles = { RA_x = { gain = 1 } }\n",
        r"reflex.muscles.RA_x: the model has no muscle 'RA_x'; muscles: RA_r, RA_l",
    ),
    (
        "delay below one step",
        "[reflex]\nenabled = true\ndelay_ms = 2.0\n",
        r"reflex: a delay of 2 ms is shorter than one integration step \(5 ms",
    ),
    (
        "swept delay below one step",
        "[sweep]\ndelay_ms = [20, 1]\n",
        r"reflex: a delay of 1 ms is shorter than one integration step",
    ),
    (
        "sweep with delay overrides",
        "[reflex]\nenabled = true\ngroups = { IL = { delay_ms = 30 } }\n[sweep]\ngain = [1, 2]\n",
        r"sweep: per-group or per-muscle delay_ms in \[reflex\] cannot",
    ),
    (
        "gain ratio undefined",
        "[reflex]\ngain = 0\ngroups = { IL = { gain = 30 } }\n[sweep]\ngain = [1, 2]\n",
        r"reflex.gain = 0 with gain overrides",
    ),
]


@pytest.mark.parametrize(
    "label, table, match", BAD_FORWARD_BUILD, ids=[b[0] for b in BAD_FORWARD_BUILD]
)
def test_bad_forward_setup_is_rejected_at_build(tmp_path, label, table, match):
    s = _load(tmp_path, FORWARD_MOTION + table)
    model, motion, _ = build(s)
    with pytest.raises(InputError, match=match):
        build_forward(s, model, motion)


def test_bundled_case2_and_case3():
    c2, c3 = load_scenario("case2"), load_scenario("case3")
    assert c2.motion == c3.motion == load_scenario("case1").motion
    assert c2.sweep.gain == (0.0, 100.0, 200.0, 300.0, 450.0, 600.0, 1000.0, 2000.0)
    assert not c2.stability.enabled and c3.stability == load_scenario("case1-stable").stability
    for s in (c2, c3):
        assert s.reflex.enabled and s.reflex.gain == 300.0 and s.reflex.delay_ms == 20.0
        p = s.perturbation.perturbation()
        assert (p.magnitude, p.onset, p.duration, p.shape) == (30.0, 0.15, 0.07, "rectangular")
        np.testing.assert_allclose(p.direction, [0.0, 0.0, -1.0])
    assert not c3.sweep.active
