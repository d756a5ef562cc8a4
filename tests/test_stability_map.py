"""``spinestab stability-map``: files, their agreement with the API, errors."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import spinestab as ss
from spinestab import cli
from spinestab.analysis.loop import delayed_loop
from spinestab.analysis.maps import abscissa
from spinestab.forward.reflex import reflex_gains
from spinestab.mechanics.stability import StiffnessModel
from spinestab.study.stability_map import frame_indices, gain_pattern


def _rows(path: Path) -> list[dict]:
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def _run(capsys, *argv) -> tuple[int, str, str]:
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_stability_map_writes_maps_that_match_the_api(tmp_path, capsys, trunk48):
    out = tmp_path / "map"
    code, stdout, err = _run(
        capsys,
        "stability-map",
        "case2",
        "--out",
        out,
        "--times",
        0.25,
        "--resolution",
        5,
        "--gain-max",
        800,
        "--delay-max-ms",
        40,
    )
    assert code == 0, err
    assert "t = 0.25 s" in stdout and "20.0 ms" in stdout
    for name in ("abscissa_map.csv", "critical_gains.csv", "roots.csv", "meta.json"):
        assert (out / name).is_file()
    assert (out / "figures" / "stability_map_t0250ms.png").is_file()
    rows = _rows(out / "abscissa_map.csv")
    assert len(rows) == 25
    # Recompute two cells through the API: case2 is plain feed-forward, g = 300, c = 0.25.
    task = ss.point_to_point(
        [0, 0, 0], ss.from_clinical_deg([60, 0, 0]), duration=1.0, rate_hz=1000
    )
    so = ss.static_optimization(trunk48, task)
    loop = delayed_loop(
        trunk48,
        so.frames,
        so.activation,
        reflex_gains(trunk48, gain=1.0),
        stiffness=StiffnessModel(),
    )
    for r in (rows[7], rows[18]):
        expect = abscissa(loop, 250, float(r["gain"]), 1e-3 * float(r["delay_ms"]))
        assert float(r["max_real_per_s"]) == pytest.approx(expect, rel=1e-7, abs=1e-9)
        assert (r["stable"] == "1") == (expect < 0)
    crit = _rows(out / "critical_gains.csv")
    by_delay = {float(r["delay_ms"]): r for r in crit}
    # A stable interval at 10 ms; at 20 ms the oscillation is unstable before the last drift
    # mode is stabilised (docs/delay-stability.md, section 3).
    assert float(by_delay[10.0]["lower_gain"]) < float(by_delay[10.0]["upper_gain"])
    assert by_delay[20.0]["lower_gain"] == by_delay[20.0]["upper_gain"] == "nan"
    roots = _rows(out / "roots.csv")
    assert max(float(r["residual"]) for r in roots[:2]) < 1e-12
    meta = json.loads((out / "meta.json").read_text())
    assert meta["gain_axis_of_scenario"] == 300.0 and meta["rectification"] == 0.5


def test_stability_map_bad_options_exit_2_with_one_line(tmp_path, capsys):
    for args, match in (
        (("--times", 5.0), "--times: every time must lie within the motion"),
        (("--gain-max", -1), "--gain-max"),
        (("--delay-max-ms", "nan"), "--delay-max-ms"),
        (("--rectification", 1.5), "--rectification"),
        (("--resolution", 1), "--resolution"),
        (("--flexion-deg", 10), "give both or neither"),
        (("--flexion-deg", 100, "--lateral-bend-deg", 0), "--flexion-deg: angles"),
        (("--flexion-deg", 0, "--lateral-bend-deg", 0, "--delay-margin-ms", -5), "margin"),
    ):
        code, _, err = _run(
            capsys, "stability-map", "case2", "--out", tmp_path / "x", "--no-figures", *args
        )
        assert code == 2, err
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("spinestab: error: ") and match in err
        assert not (tmp_path / "x").exists()


def test_stability_map_runs_as_a_subprocess(tmp_path):
    out = tmp_path / "m"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "spinestab.cli",
            "stability-map",
            "case1",
            "--out",
            str(out),
            "--resolution",
            "3",
            "--no-figures",
            "--times",
            "0",
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    assert (out / "roots.csv").is_file() and not (out / "figures").exists()


def test_gain_pattern_scales_group_gains_with_the_largest(trunk48):
    reflex = reflex_gains(trunk48, gain=300.0, groups={"RA": {"gain": 600.0}})
    unit, top = gain_pattern(trunk48, reflex)
    assert top == 600.0
    np.testing.assert_allclose(unit.gain * top, reflex.gain)


def test_frame_indices_are_the_nearest_frames():
    t = np.linspace(0.0, 1.0, 11)
    np.testing.assert_array_equal(frame_indices(t, [0.0, 0.26, 1.0]), [0, 3, 10])


def test_posture_map_option_writes_the_least_coactivation_of_each_posture(
    tmp_path, capsys, trunk48
):
    from spinestab.analysis.coactivation import least_coactivation
    from spinestab.conventions import from_clinical_deg

    out = tmp_path / "p"
    code, _, err = _run(
        capsys,
        "stability-map",
        "case2",
        "--out",
        out,
        "--times",
        0.0,
        "--resolution",
        3,
        "--flexion-deg",
        0,
        30,
        "--lateral-bend-deg",
        10,
        "--delay-margin-ms",
        20,
    )
    assert code == 0, err
    assert (out / "figures" / "posture_map.png").is_file()
    rows = _rows(out / "posture_map.csv")
    assert [(float(r["flexion_deg"]), float(r["lateral_bend_right_deg"])) for r in rows] == [
        (0.0, 10.0),
        (30.0, 10.0),
    ]
    res = least_coactivation(
        trunk48, from_clinical_deg([0.0, 10.0, 0.0]), reflex_gains(trunk48, gain=300.0), 0.02
    )
    assert float(rows[0]["reflex_least_sum_sq"]) == pytest.approx(
        np.sum(res.activation**2), rel=1e-6
    )
    assert float(rows[0]["reflex_compression_N"]) == pytest.approx(res.compression, rel=1e-6)
    assert json.loads((out / "meta.json").read_text())["posture_map"]["delay_margin_s"] == 0.02


def test_posture_map_without_a_reflex_table_takes_the_papers(tmp_path, capsys, trunk48):
    """A scenario whose forward run has no reflex (only a pulse): the posture map takes the
    [reflex] defaults, the paper's g = 300 (it stopped with an internal error before)."""
    from spinestab.analysis.coactivation import least_coactivation
    from spinestab.analysis.postures import OUTCOMES
    from spinestab.conventions import from_clinical_deg

    s = tmp_path / "pulse.toml"
    s.write_text(
        '[motion]\ntype = "point_to_point"\ntarget_deg = { flexion = 30.0 }\n'
        "duration_s = 0.5\nrate_hz = 100.0\n[perturbation]\nenabled = true\n"
    )
    out = tmp_path / "p"
    code, _, err = _run(
        capsys, "stability-map", s, "--out", out, "--times", 0.0, "--resolution", 2,
        "--delay-max-ms", 5, "--no-figures", "--flexion-deg", 20, "--lateral-bend-deg", 0,
    )  # fmt: skip
    assert code == 0, err
    (row,) = _rows(out / "posture_map.csv")
    res = least_coactivation(
        trunk48, from_clinical_deg([20.0, 0.0, 0.0]), reflex_gains(trunk48, gain=300.0), 0.02
    )
    assert OUTCOMES[int(float(row["reflex_outcome"]))] == res.outcome
    if res.outcome in ("plain", "found"):
        expect = np.sum(res.activation**2)
        assert float(row["reflex_least_sum_sq"]) == pytest.approx(expect, rel=1e-6)
    else:  # at 20 deg a flexion drift that no co-activation stops at g = 300 (analysis.drift)
        assert res.outcome == "unreachable" and np.isnan(float(row["reflex_least_sum_sq"]))
