"""``spinestab import-osim``: straight lines from OpenSim models, read without OpenSim;
checked against OpenSim itself, the real Christophy et al. (2012) model and the round trip
export -> import."""

from __future__ import annotations

import csv
import importlib.util
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from spinestab import cli
from spinestab.errors import InputError
from spinestab.io.muscle_table import load_model, muscle_table_text, read_muscle_table
from spinestab.io.osim import osim_bytes
from spinestab.io.osim_import import path_moment_arm_errors, read_osim_muscles

REPO = Path(__file__).resolve().parents[1]
CHRISTOPHY = REPO / "tests" / "data" / "christophy2012_lumbar.osim"
SKELETON = (
    REPO
    / "data"
    / "source"
    / "christophy2012"
    / "Christophy2012_axialRotationUpd_skeletonOnly.osim"
)
#: Bodies of the Christophy model on the pelvis side (the sheath is welded to the pelvis in
#: the test model, tests/data/README.md).
CHRISTOPHY_PELVIS = ("pelvis", "sacrum", "Abdomen")


def _derive():
    spec = importlib.util.spec_from_file_location(
        "derive_trunk48", REPO / "scripts" / "derive_trunk48.py"
    )
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("osim") / "trunk.osim"
    path.write_bytes(osim_bytes(load_model()))
    return path


def test_export_then_import_gives_the_same_table(exported, tmp_path, capsys):
    model = load_model()
    result = read_osim_muscles(exported, ["pelvis"])
    m, got = model.muscles, result.muscles
    assert result.joint == "L5_S1" and result.trunk_bodies == ("trunk",)
    assert (got.names, got.groups, got.sides) == (m.names, m.groups, m.sides)
    np.testing.assert_array_equal(got.origin_S, m.origin_S)
    np.testing.assert_array_equal(got.insertion_T, m.insertion_T)
    np.testing.assert_array_equal(got.optimal_length, m.optimal_length)
    for a, b in ((got.pcsa, m.pcsa), (got.passive_slack_length, m.passive_slack_length)):
        np.testing.assert_allclose(a, b, rtol=4e-16, atol=0)  # f_max / sigma and l_opt x0: ulps
    out = tmp_path / "muscles.csv"
    code = cli.main(["import-osim", str(exported), "--pelvis-bodies", "pelvis", "--out", str(out)])
    assert code == 0, capsys.readouterr().err
    assert "48 muscles crossing L5_S1; 0 skipped" in capsys.readouterr().out
    back = read_muscle_table(out)
    np.testing.assert_allclose(back.passive_slack_length, m.passive_slack_length, rtol=4e-16)
    assert back.names == m.names
    report_text = out.with_name("muscles.report.csv").read_text(encoding="utf-8")
    report = list(csv.DictReader(report_text.splitlines()))
    assert len(report) == 48 and {r["imported"] for r in report} == {"yes"}
    assert max(float(r["moment_arm_error_m"]) for r in report) < 1e-8


@pytest.fixture(scope="module")
def christophy():
    return read_osim_muscles(CHRISTOPHY, CHRISTOPHY_PELVIS)


def test_christophy_lines_are_the_crossing_segments_of_the_source(christophy):
    source = _derive()
    origins = source.read_body_origins()  # the derivation's own reading of the skeleton
    fascicles = source.read_fascicles()
    pelvis = set(CHRISTOPHY_PELVIS)
    crossing = {}
    for name, f in fascicles.items():
        sides = [b not in pelvis for b, _ in f.points]
        changes = [k for k in range(1, len(sides)) if sides[k] != sides[k - 1]]
        if len(changes) == 1:
            k = changes[0]
            pts = [origins[b] + p for b, p in f.points]
            a, b = (k - 1, k) if not sides[k - 1] else (k, k - 1)
            crossing[name] = (pts[a], pts[b], f)
    got = christophy.muscles
    assert set(got.names) == set(crossing) and got.n == 166
    assert {r.name for r in christophy.skipped} == set(fascicles) - set(crossing)
    assert all("does not cross L5_S1_IVDjnt" in r.reason for r in christophy.skipped)
    for i, name in enumerate(got.names):
        origin, insertion, f = crossing[name]
        np.testing.assert_allclose(got.origin_S[i], origin, atol=1e-12)
        np.testing.assert_allclose(got.insertion_T[i], insertion, atol=1e-12)
        assert got.pcsa[i] == pytest.approx(f.max_force / 0.55e6, rel=1e-15)
    # Two-point fascicles are the derivation's lines; the others keep their constant rest.
    two = [n for n in got.names if len(fascicles[n].points) == 2]
    assert len(two) > 120
    for n in two:
        i = got.names.index(n)
        o, t = source.fascicle_line(fascicles[n], origins)
        np.testing.assert_allclose(got.origin_S[i], o, atol=1e-12)
        np.testing.assert_allclose(got.insertion_T[i], t, atol=1e-12)


def test_christophy_lengths_follow_the_source_parameters(christophy):
    text = CHRISTOPHY.read_text(encoding="utf-8")
    rep = {r.name: r for r in christophy.reports}
    got = christophy.muscles
    i = got.names.index("Ps_L1_VB_r")  # two points: no rest length
    f_o, l_ts = 0.1841, 0.0647
    alpha = math.radians(10.699986824068)
    assert rep["Ps_L1_VB_r"].rest_length_m == 0.0 and "Ps_L1_VB_r" in text
    assert got.optimal_length[i] == pytest.approx(l_ts + f_o * math.cos(alpha), rel=1e-12)
    assert got.passive_slack_length[i] == got.optimal_length[i]  # Thelen: both at l~ = 1
    multi = [r for r in christophy.reports if r.imported and r.via_points_dropped]
    assert len(multi) > 20 and all(r.rest_length_m > 0 for r in multi)


def test_christophy_points_and_moment_arms_agree_with_opensim(christophy):
    osim = pytest.importorskip("opensim")
    om = osim.Model(str(CHRISTOPHY))
    state = om.initSystem()
    centre = om.getJointSet().get("L5_S1_IVDjnt").getChildFrame().getPositionInGround(state)
    c = np.array([centre.get(i) for i in range(3)])
    for name, ends in christophy.points.items():
        i = christophy.muscles.names.index(name)
        for (body, loc), mine in zip(
            ends, (christophy.muscles.origin_S[i], christophy.muscles.insertion_T[i])
        ):
            p = om.getBodySet().get(body).findStationLocationInGround(state, osim.Vec3(*loc))
            np.testing.assert_allclose([p.get(k) - c[k] for k in range(3)], mine, atol=1e-12)
    # With a rigid pelvis and trunk only the crossing segment changes length: the lines'
    # moment arms are the full paths' (via points included), to the differencing error.
    errors = path_moment_arm_errors(christophy)
    assert len(errors) == 166 and max(errors.values()) < 1e-8


WRAPPED = "RA_r"


def _vec(v) -> str:
    return " ".join(repr(float(x)) for x in v)


def _muscle_block(text: str, name: str) -> tuple[int, int]:
    start = text.index(f'<RigidTendonMuscle name="{name}">')
    return start, text.index("</RigidTendonMuscle>", start)


def _edit_muscle(text: str, name: str, old: str, new: str) -> str:
    start, end = _muscle_block(text, name)
    block = text[start:end]
    assert old in block, (name, old)
    return text[:start] + block.replace(old, new, 1) + text[end:]


@pytest.fixture(scope="module")
def edited(exported) -> Path:
    """The exported model edited as a user's model would read: a wrapping cylinder on
    RA_r, a moving point on the pelvis (sliding 5 cm/rad upwards with lumbar_extension) and
    a conditional point (inactive at upright) on EO12_r, a trunk-side via point on LT78_r,
    and QL_ant_r with both ends on the pelvis."""
    m = load_model().muscles
    text = exported.read_text(encoding="utf-8")
    i = m.names.index(WRAPPED)
    mid = 0.5 * (m.origin_S[i] + m.insertion_T[i])
    cylinder = (
        '<WrapObjectSet name="wrapobjectset"><objects><WrapCylinder name="belly">'
        f"<xyz_body_rotation>0 0 0</xyz_body_rotation><translation>{_vec(mid - [0.03, 0, 0])}"
        "</translation><radius>0.04</radius><length>0.4</length></WrapCylinder></objects>"
        "<groups /></WrapObjectSet>"
    )
    text = text.replace('<Body name="pelvis">', '<Body name="pelvis">' + cylinder, 1)
    wrap = (
        '<PathWrapSet name="pathwrapset"><objects><PathWrap name="RA_r_belly"><wrap_object>'
        "belly</wrap_object><method>hybrid</method><range>-1 -1</range></PathWrap></objects>"
        "<groups /></PathWrapSet></GeometryPath>"
    )
    text = _edit_muscle(text, WRAPPED, "</GeometryPath>", wrap)
    j = m.names.index("EO12_r")
    o = m.origin_S[j]
    coord = "<socket_{0}_coordinate>/jointset/L5_S1/lumbar_extension</socket_{0}_coordinate>"
    moving = (
        '<MovingPathPoint name="EO12_r_moving"><socket_parent_frame>/bodyset/pelvis'
        "</socket_parent_frame>"
        f'<x_location><Constant name="function"><value>{float(o[0])!r}</value>'
        "</Constant></x_location>"
        f'<y_location><LinearFunction name="function"><coefficients>0.05 {float(o[1]) + 0.03!r}'
        "</coefficients></LinearFunction></y_location>"
        f'<z_location><Constant name="function"><value>{float(o[2])!r}</value>'
        "</Constant></z_location>"
        + "".join(coord.format(a) for a in "xyz")  # OpenSim wants all three sockets
        + "</MovingPathPoint>"
    )
    conditional = (
        '<ConditionalPathPoint name="EO12_r_conditional"><socket_parent_frame>/bodyset/trunk'
        f"</socket_parent_frame><location>{_vec(m.insertion_T[j] * 0.5)}</location>"
        "<socket_coordinate>/jointset/L5_S1/lumbar_extension</socket_coordinate>"
        "<range>0.2 1</range></ConditionalPathPoint>"
    )
    text = _edit_muscle(
        text,
        "EO12_r",
        '<PathPoint name="EO12_r_insertion">',
        moving + conditional + '<PathPoint name="EO12_r_insertion">',
    )
    k = m.names.index("LT78_r")
    top = (
        '<PathPoint name="LT78_r_top"><socket_parent_frame>/bodyset/trunk</socket_parent_frame>'
        f"<location>{_vec(m.insertion_T[k] + [0.0, 0.08, 0.0])}</location></PathPoint></objects>"
    )
    text = _edit_muscle(text, "LT78_r", "</objects>", top)
    text = _edit_muscle(
        text,
        "QL_ant_r",
        "/bodyset/trunk</socket_parent_frame>",
        "/bodyset/pelvis</socket_parent_frame>",
    )
    out = exported.with_name("edited.osim")
    out.write_text(text, encoding="utf-8")
    return out


def test_wrapping_conditional_and_moving_points_are_reported(edited):
    result = read_osim_muscles(edited, ["pelvis"])
    rep = {r.name: r for r in result.reports}
    m = load_model().muscles
    got = result.muscles
    assert rep[WRAPPED].wrap_objects == ("belly",) and rep[WRAPPED].imported
    i = got.names.index(WRAPPED)
    np.testing.assert_array_equal(got.origin_S[i], m.origin_S[m.names.index(WRAPPED)])
    eo = rep["EO12_r"]
    assert (eo.conditional_inactive, eo.moving_evaluated, eo.n_points) == (1, 1, 3)
    j, k = got.names.index("EO12_r"), m.names.index("EO12_r")
    np.testing.assert_allclose(got.origin_S[j], m.origin_S[k] + [0.0, 0.03, 0.0], atol=1e-15)
    lt = rep["LT78_r"]
    assert lt.via_points_dropped == 1 and lt.rest_length_m == pytest.approx(0.08)
    n = got.names.index("LT78_r")
    l0 = m.optimal_length[m.names.index("LT78_r")]
    assert got.optimal_length[n] == pytest.approx(l0 - 0.08, abs=1e-12)
    assert (
        not rep["QL_ant_r"].imported and "every point is on pelvis-side" in rep["QL_ant_r"].reason
    )
    assert "QL_ant_r" not in got.names and got.n == 47


def test_what_the_reduction_costs_is_measured_with_opensim(edited):
    pytest.importorskip("opensim")
    result = read_osim_muscles(edited, ["pelvis"])
    errors = path_moment_arm_errors(result)
    assert errors[WRAPPED] > 1e-3  # the cylinder lengthens the flexion moment arm
    # The moving point, 3 cm straight above the origin, slides up 5 cm/rad: the segment
    # below it lengthens by 0.05 per radian, the line above it shortens by 0.05 u_y.
    i = result.muscles.names.index("EO12_r")
    u = result.muscles.insertion_T[i] - result.muscles.origin_S[i]
    expected = 0.05 * (1.0 - u[1] / np.linalg.norm(u))
    assert errors["EO12_r"] == pytest.approx(expected, rel=1e-6)
    assert errors["LT78_r"] < 1e-8  # a trunk-side via point costs nothing
    others = [v for n, v in errors.items() if n not in (WRAPPED, "EO12_r")]
    assert max(others) < 1e-8


def _bad(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "bad.osim"
    path.write_text(text, encoding="utf-8")
    return path


def test_malformed_models_name_the_file_and_line(tmp_path, exported):
    with pytest.raises(InputError, match=r"bad.osim, line 3, column \d+: not well-formed XML"):
        read_osim_muscles(_bad(tmp_path, '<?xml version="1.0"?>\n<a>\n<b></a>\n'), ["pelvis"])
    old = '<?xml version="1.0"?>\n<OpenSimDocument Version="10500"><Model/></OpenSimDocument>\n'
    with pytest.raises(InputError, match="Version='10500'.*OpenSim 2, 3 and 4"):
        read_osim_muscles(_bad(tmp_path, old), ["pelvis"])
    with pytest.raises(InputError, match="no muscle crosses L5_S1_IVDjnt.*has no muscles"):
        read_osim_muscles(SKELETON, ["pelvis", "sacrum"])
    with pytest.raises(InputError, match="pelvis bodies femur not in the model"):
        read_osim_muscles(exported, ["femur"])
    with pytest.raises(InputError, match="no joint 'L4_L5'"):
        read_osim_muscles(exported, ["pelvis"], joint="L4_L5")
    text = exported.read_text(encoding="utf-8")
    line = text[: text.index("<location>")].count("\n") + 1
    broken = text.replace("<location>", "<location>1 x ", 1)
    with pytest.raises(InputError, match=rf"bad.osim, line {line}: <location> .* not a list"):
        read_osim_muscles(_bad(tmp_path, broken), ["pelvis"])
    flat = text.replace(
        "/bodyset/trunk</socket_parent_frame>", "/bodyset/pelvis</socket_parent_frame>"
    )
    with pytest.raises(InputError, match="no muscle crosses L5_S1.*RA_r: does not cross"):
        read_osim_muscles(_bad(tmp_path, flat), ["pelvis"])


def test_import_command_exits_2_on_bad_input(tmp_path, exported, capsys):
    out = tmp_path / "m.csv"
    code = cli.main(
        ["import-osim", str(SKELETON), "--pelvis-bodies", "pelvis", "sacrum", "--out", str(out)]
    )
    assert code == 2 and "has no muscles" in capsys.readouterr().err
    code = cli.main(["import-osim", str(exported), "--pelvis-bodies", "hip", "--out", str(out)])
    assert code == 2 and "hip" in capsys.readouterr().err and not out.exists()
    out.write_text("mine", encoding="utf-8")
    code = cli.main(["import-osim", str(exported), "--pelvis-bodies", "pelvis", "--out", str(out)])
    assert code == 2 and "exists" in capsys.readouterr().err
    assert out.read_text(encoding="utf-8") == "mine"


def _import(exported, *args):
    return cli.main(["import-osim", str(exported), "--pelvis-bodies", "pelvis", *map(str, args)])


def test_import_never_replaces_a_file_the_user_did_not_name(tmp_path, exported, capsys):
    """--overwrite replaces the files the user named: the default report next to --out is
    replaced only when it is a report spinestab wrote (a user's notes of that name were
    replaced); the input model, the other output of the command, and a report in a missing
    folder are refused before anything is written (the table was written, then the report
    failed)."""
    out = tmp_path / "mine.csv"
    notes = tmp_path / "mine.report.csv"
    notes.write_text("my own report notes\n", encoding="utf-8")
    assert _import(exported, "--out", out, "--overwrite") == 2
    assert "is not a report spinestab wrote" in capsys.readouterr().err
    assert notes.read_text(encoding="utf-8") == "my own report notes\n" and not out.exists()
    notes.unlink()
    assert _import(exported, "--out", out) == 0
    assert _import(exported, "--out", out, "--overwrite") == 0  # its own report: replaced
    capsys.readouterr()
    copy = tmp_path / "model.osim"
    copy.write_bytes(exported.read_bytes())
    assert _import(copy, "--out", copy, "--overwrite") == 2
    assert "is the input" in capsys.readouterr().err
    assert copy.read_bytes() == exported.read_bytes()
    same = tmp_path / "same.csv"
    assert _import(exported, "--out", same, "--report", same, "--overwrite") == 2
    assert "named twice" in capsys.readouterr().err and not same.exists()
    lone = tmp_path / "lone.csv"
    assert _import(exported, "--out", lone, "--report", tmp_path / "none" / "r.csv") == 2
    assert "no folder" in capsys.readouterr().err and not lone.exists()


def test_export_refuses_to_replace_its_input(tmp_path, capsys):
    """export-osim --model X --out X --overwrite replaced the muscle table by the model."""
    table = tmp_path / "my.csv"
    table.write_text(muscle_table_text(load_model()), encoding="utf-8")
    before = table.read_bytes()
    code = cli.main(["export-osim", "--model", str(table), "--out", str(table), "--overwrite"])
    assert code == 2 and "is the input" in capsys.readouterr().err
    assert table.read_bytes() == before


def _with_defaults(text: str, defaults: dict[str, float]) -> str:
    """The model text with these coordinates' default values (either document layout)."""
    for name, value in defaults.items():
        start = text.index(f'<Coordinate name="{name}">')
        a = text.index("<default_value>", start)
        b = text.index("</default_value>", a)
        text = text[:a] + f"<default_value>{value!r}" + text[b:]
    return text


def _opensim_poses(osim, path: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    om = osim.Model(str(path))
    state = om.initSystem()  # assembles: the couplers set the dependent coordinates
    out = {}
    bodies = om.getBodySet()
    for i in range(bodies.getSize()):
        T = bodies.get(i).getTransformInGround(state)
        p, R = T.p(), T.R()
        out[bodies.get(i).getName()] = (
            np.array([[R.get(a, b) for b in range(3)] for a in range(3)]),
            np.array([p.get(a) for a in range(3)]),
        )
    return out


@pytest.mark.parametrize("source", ["skeleton", "christophy"])
def test_bodies_are_placed_as_opensim_places_them_at_a_flexed_twisted_default(source, tmp_path):
    """The OpenSim 2 skeleton (joints inside bodies) and the OpenSim 4 model, with the
    independent lumbar coordinates' defaults at 35 deg flexion, 12 deg bending, 20 deg
    rotation: the couplers move every level, and the bodies land where OpenSim puts them."""
    osim = pytest.importorskip("opensim")
    from spinestab.io.osim_import import _Model

    path = SKELETON if source == "skeleton" else CHRISTOPHY
    defaults = {"flex_extension": -0.61, "lat_bending": 0.21, "axial_rotation": 0.35}
    edited = tmp_path / path.name
    edited.write_text(_with_defaults(path.read_text(encoding="utf-8"), defaults), "utf-8")
    mine = _Model(edited)
    assert mine.couplers == 12
    theirs = _opensim_poses(osim, edited)
    assert set(theirs) <= set(mine.bodies)
    for body, (R, p) in theirs.items():
        np.testing.assert_allclose(mine.pose[body].R, R, atol=1e-12, err_msg=body)
        np.testing.assert_allclose(mine.pose[body].p, p, atol=1e-12, err_msg=body)
    assert abs(mine.pose["torso"].R[0, 1]) > 0.3  # the torso really is flexed


def test_a_non_default_reference_pose_turns_the_insertions(exported, tmp_path):
    """An export with default coordinates q: the import's T = S at that pose, so the
    insertions come back as R_ST(q) times spinestab's."""
    from spinestab.mechanics import kinematics

    q = np.array([-0.4, 0.15, -0.25])
    text = _with_defaults(
        exported.read_text(encoding="utf-8"),
        dict(zip(("lumbar_extension", "lumbar_bending", "lumbar_rotation"), q.tolist())),
    )
    path = tmp_path / "posed.osim"
    path.write_text(text, encoding="utf-8")
    result = read_osim_muscles(path, ["pelvis"])
    m = load_model().muscles
    R = kinematics.rotation(q)[0]
    np.testing.assert_allclose(result.muscles.insertion_T, m.insertion_T @ R.T, atol=1e-15)
    np.testing.assert_array_equal(result.muscles.origin_S, m.origin_S)


def test_an_import_that_would_not_load_writes_nothing(tmp_path, exported, capsys):
    """16 500 N is a valid OpenSim muscle, but at 0.55 MPa it is 300 cm^2, above the muscle
    table's 200 cm^2 (more than any human muscle): nothing is written."""
    text = exported.read_text(encoding="utf-8")
    start = text.index('<RigidTendonMuscle name="RA_r">')
    a = text.index("<max_isometric_force>", start) + len("<max_isometric_force>")
    b = text.index("</max_isometric_force>", a)
    path = tmp_path / "big.osim"
    path.write_text(text[:a] + "16500" + text[b:], encoding="utf-8")
    out = tmp_path / "m.csv"
    code = cli.main(["import-osim", str(path), "--pelvis-bodies", "pelvis", "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and "would not load (muscle 'RA_r' as a table row: column 'pcsa_cm2'" in err, (
        err
    )
    assert "m.csv, line" not in err
    assert not out.exists() and not out.with_name("m.report.csv").exists()


@pytest.mark.parametrize(
    ("tag", "value", "allowed"),
    [
        ("optimal_fiber_length", "0", "(0, 10]"),
        ("max_isometric_force", "-5", "(0, 100000]"),
        ("tendon_slack_length", "-0.1", "[0, 10]"),
        ("pennation_angle_at_optimal", "2", "[0, 1.5]"),
    ],
)
def test_a_muscle_parameter_out_of_range_is_named(tmp_path, exported, capsys, tag, value, allowed):
    """A zero fibre length (OpenSim itself fails inside initSystem() on it), a negative
    force or slack length, a pennation beyond 86 deg: exit 2 naming the file, line, muscle,
    element, value and range; nothing written."""
    text = exported.read_text(encoding="utf-8")
    start = text.index('<RigidTendonMuscle name="RA_r">')
    end = text.index("</RigidTendonMuscle>", start)
    body = text[start:end]
    if f"<{tag}>" in body:
        a = text.index(f"<{tag}>", start) + len(f"<{tag}>")
        text = text[:a] + value + text[text.index(f"</{tag}>", a) :]
    else:
        a = start + len('<RigidTendonMuscle name="RA_r">')
        text = text[:a] + f"<{tag}>{value}</{tag}>" + text[a:]
    path = tmp_path / "bad.osim"
    path.write_text(text, encoding="utf-8")
    out = tmp_path / "m.csv"
    code = cli.main(["import-osim", str(path), "--pelvis-bodies", "pelvis", "--out", str(out)])
    err = capsys.readouterr().err
    expected = f"<RigidTendonMuscle name='RA_r'>: <{tag}> {float(value)!r} is outside the allowed"
    assert code == 2 and "bad.osim, line " in err and expected in err and allowed in err, err
    assert "internal error" not in err
    assert not out.exists() and not out.with_name("m.report.csv").exists()


@pytest.mark.parametrize(
    ("data", "match"),
    [
        (b"", "line 1, column 1: not well-formed XML"),
        (b'<?xml version="1.0"?>\n<OpenSimDocument Version="40000">\n<Model>', "line 3"),
        (b"\x00\x01binary", "not well-formed XML"),
        (b"<Muscles/>", "not an OpenSim model"),
    ],
)
def test_hostile_model_files_exit_2(tmp_path, capsys, data, match):
    path = tmp_path / "x.osim"
    path.write_bytes(data)
    code = cli.main(
        ["import-osim", str(path), "--pelvis-bodies", "pelvis", "--out", str(tmp_path / "o.csv")]
    )
    err = capsys.readouterr().err
    assert code == 2 and "x.osim" in err and match in err, err


def test_export_refuses_a_file_inside_the_package(tmp_path, capsys):
    """--out inside the installed package (its bundled model and scenarios live there) is
    refused with --overwrite too; nothing is written there."""
    import spinestab

    target = Path(spinestab.__file__).parent / "data" / "exported-by-a-test.osim"
    code = cli.main(["export-osim", "--out", str(target), "--overwrite"])
    assert code == 2 and "inside the spinestab package" in capsys.readouterr().err
    assert not target.exists()
