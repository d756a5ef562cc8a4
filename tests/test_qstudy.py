"""The q study (paper Table II, Fig. 8): table shape, values against a direct linearisation,
readings of "percent of the flexion", sign patterns, written files."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest

import spinestab as ss
from spinestab.mechanics.stability import StiffnessModel, linearize
from spinestab.optimize.static import static_optimization
from spinestab.scenario.document import load_scenario, with_motion_rate
from spinestab.status import Status
from spinestab.study import qstudy
from test_config import needs_bundled

#: Coarse sampling keeps the study fast; every frame is independent.
RATE_HZ = 100.0
#: The same linearisation computed twice. [1/s]
ATOL_EIG = 1e-12


@pytest.fixture(scope="module")
def study():
    model = ss.load_model()
    task = ss.point_to_point(
        [0, 0, 0], ss.from_clinical_deg([60, 0, 0]), duration=1.0, rate_hz=RATE_HZ
    )
    return qstudy.qstudy(model, task, coactivation_q=(4.0, 10.0))


def test_paper_table_is_stored_with_its_shape():
    assert set(qstudy.PAPER_TABLE_II) == set(qstudy.PAPER_Q)
    assert all(len(row) == len(qstudy.PAPER_PERCENTS) for row in qstudy.PAPER_TABLE_II.values())
    # Zeinali-Davarani et al. 2008, Table II: corner cells
    assert qstudy.PAPER_TABLE_II[2.0][0] == 21.33 and qstudy.PAPER_TABLE_II[10.0][-1] == -0.51


@needs_bundled
def test_table_shape_and_frames(study):
    for reading in qstudy.READINGS:
        for geometric in (False, True):
            assert study.table(reading=reading, geometric=geometric).shape == (7, 7)
    # percent of the movement time at 100 Hz: frames 5, 15, ..., 85
    np.testing.assert_array_equal(study.frames("time"), [5, 15, 25, 35, 65, 75, 85])
    # percent of the flexion angle: the posture that has covered p of the 60 deg
    flexion = ss.to_clinical_deg(study.plain.motion.q)[:, 0]
    for k, p in zip(study.frames("angle"), qstudy.PAPER_PERCENTS):
        assert abs(flexion[k] - 0.6 * p) <= np.abs(np.diff(flexion)).max()
    with pytest.raises(ValueError, match="reading must be one of"):
        study.frames("angle_deg")


@needs_bundled
@pytest.mark.parametrize(
    "q, percent, geometric", [(2.0, 5.0, False), (8.0, 65.0, False), (5.0, 85.0, True)]
)
def test_cells_match_a_direct_linearisation(study, q, percent, geometric):
    model, motion = study.plain.model, study.plain.motion
    plain = static_optimization(model, motion)
    stiffness = StiffnessModel(kind="bergmark", q=q, geometric=geometric, velocity=False)
    direct = linearize(model, plain.frames, plain.activation, stiffness=stiffness).max_real
    k = int(round(percent / 100.0 * (motion.n_frames - 1)))
    i, j = study.q_values.index(q), study.percents.index(percent)
    assert study.table(geometric=geometric)[i, j] == pytest.approx(direct[k], abs=ATOL_EIG)


@needs_bundled
def test_sign_summary_against_paper(study):
    rows = qstudy.sign_summary(study)
    assert len(rows) == 7 * 2 * 2
    row = next(r for r in rows if r["q"] == 10.0 and r["reading"] == "time" and not r["geometric"])
    assert row["paper_pattern"] == "-------" and row["paper_stable_cells"] == 7
    assert row["pattern"] == qstudy.sign_pattern(study.table()[-1])
    assert row["agreeing_cells"] == sum(a == b for a, b in zip(row["pattern"], "-------"))
    # Near upright the unconstrained solution is unstable for every q on the bundled model
    # (gravity beats the stiffness of the few active flexors), late in flexion it is stable.
    assert np.all(study.table()[:, 0] > 0) and np.all(study.table()[2:, -1] < 0)
    # more stiffness, more stable frames
    fractions = [
        r["stable_frame_fraction"] for r in rows if r["reading"] == "time" and not r["geometric"]
    ]
    assert fractions == sorted(fractions)


@needs_bundled
def test_constrained_solutions_add_early_coactivation(study):
    assert study.coactivation_q == (4.0, 10.0)
    for res in study.stable:
        assert res.feasible and np.all(res.stable_stability.max_real < 0)
    rows = qstudy.coactivation_summary(study)
    lt = {r["q"]: r for r in rows if r["group"] == "LT"}
    # lower q needs more co-activation, and it is added in the first half
    assert lt[4.0]["peak_added_activation"] > lt[10.0]["peak_added_activation"] > 0.01
    assert lt[10.0]["mean_added_activation_first_half"] > abs(
        lt[10.0]["mean_added_activation_second_half"]
    )


def test_bad_arguments():
    model = ss.load_model()
    task = ss.point_to_point(
        [0, 0, 0], ss.from_clinical_deg([10, 0, 0]), duration=1.0, rate_hz=10.0
    )
    with pytest.raises(ValueError, match="every q must be > 0"):
        qstudy.qstudy(model, task, q_values=(0.0,))
    with pytest.raises(ValueError, match=r"percents must lie in \[0, 100\]"):
        qstudy.qstudy(model, task, percents=(120.0,), coactivation_q=())


@needs_bundled
def test_write_qstudy_files(study, tmp_path):
    scenario = with_motion_rate(load_scenario("case1"), RATE_HZ)
    out = qstudy.write_qstudy(study, scenario, tmp_path / "q")
    assert {p.name for p in out.iterdir()} == {
        ".spinestab-result.json",
        "scenario.toml",
        "table2.csv",
        "table2.md",
        "sign_pattern.csv",
        "coactivation.csv",
        "status.csv",
        "fig8_activation.csv",
        "meta.json",
    }
    with open(out / "table2.csv", newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 2 * 2 * 7 * 7
    cell = next(
        r
        for r in rows
        if r["q"] == "2"
        and r["percent"] == "5"
        and r["reading"] == "time"
        and r["geometric"] == "false"
    )
    assert float(cell["paper_max_real_eig_per_s"]) == 21.33 and cell["frame"] == "5"
    assert float(cell["max_real_eig_per_s"]) == pytest.approx(study.table()[0, 0], rel=1e-8)
    md = (out / "table2.md").read_text(encoding="utf-8")
    assert "(21.33)" in md and "with the geometric term" in md and "Sign pattern" in md
    header = (out / "fig8_activation.csv").read_text().splitlines()[0].split(",")
    assert header == [
        "time_s",
        "without_flexors",
        "without_extensors",
        "q4_flexors",
        "q4_extensors",
        "q10_flexors",
        "q10_extensors",
    ]
    assert json.loads((out / "meta.json").read_text())["coactivation_q"] == [4.0, 10.0]
    with open(out / "status.csv", newline="", encoding="utf-8") as fh:
        status = list(csv.DictReader(fh))
    # One row per constrained q, one column per status name, the frames add up.
    assert [r["q"] for r in status] == ["4", "10"]
    assert list(status[0]) == ["q", *(s.name for s in Status)]
    assert all(sum(int(r[s.name]) for s in Status) == study.plain.motion.n_frames for r in status)
