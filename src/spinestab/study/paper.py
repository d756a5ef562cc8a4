"""The paper's reported numbers next to ours: quantities, ``report.md`` and ``summary.json``.

Numbers read off the paper's text (NOTES §8) are compared with quantities computed from the
result objects of :func:`spinestab.study.reproduce.reproduce` (e.g. the force of a muscle group is
the summed tension of its right-side fascicles, since the paper's groups are one muscle per
side).
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from spinestab.conventions import moment_to_clinical
from spinestab.optimize.static import StableOptimizationResult, StaticOptimizationResult
from spinestab.study import qstudy as qstudy_mod
from spinestab.study.results import group_mean_activation, measures_to_report
from spinestab.study.run import ScenarioRun
from spinestab.version import __version__

OVERSHOOT_THRESHOLD_DEG = 0.5
#: Scenario tables that define the feed-forward problem (equal tables: same solution).


# --------------------------------------------------------------------------- paper numbers


@dataclass(frozen=True)
class Quantity:
    """One number of the paper next to ours.

    ``difference`` is ours minus the paper's (for a sign pattern: the number of cells
    that differ); None when either is missing or the paper's value is only a statement.
    """

    key: str
    description: str
    unit: str
    paper: float | str | None
    ours: float | str | None
    note: str = ""

    @property
    def difference(self) -> float | int | None:
        if isinstance(self.paper, str) and isinstance(self.ours, str):
            return sum(a != b for a, b in zip(self.paper, self.ours))
        if isinstance(self.paper, (int, float)) and isinstance(self.ours, (int, float)):
            return float(self.ours) - float(self.paper)
        return None

    def as_dict(self) -> dict:
        return {
            "ours": self.ours,
            "paper": self.paper,
            "difference": self.difference,
            "unit": self.unit,
            "description": self.description,
            "note": self.note,
        }


#: Paper values (NOTES §8): Case 1.
PAPER_CASE1 = {
    "peak_force_RA_N": 320.0,
    "peak_force_RA_time_s": 0.2,
    "peak_force_EO_N": 110.0,
    "peak_force_EO_time_s": 0.2,
    "peak_force_LT_N": 700.0,
    "peak_force_LT_time_s": 0.8,
    "peak_force_IL_N": 350.0,
    "peak_force_IL_time_s": 0.8,
    "stable_added_force_LT_start_N": 200.0,
    "stable_added_force_IL_start_N": 80.0,
    "coactivation_LT_start_percent": 30.0,
    "coactivation_IL_start_percent": 20.0,
    "active_share_start_plain_percent": 0.0,
    "active_share_start_stable_percent": 85.0,
    "passive_share_end_percent": 60.0,
    "compression_peak_acceleration_N": 3000.0,
    "compression_peak_acceleration_time_s": 0.2,
    "compression_peak_braking_N": 4000.0,
    "compression_peak_braking_time_s": 0.8,
    "shear_peak_acceleration_N": 200.0,
    "shear_peak_acceleration_time_s": 0.3,
}
#: Paper values (NOTES §8): Case 2 and Case 3.
PAPER_CASE2 = {
    "end_position_error_g0_deg": 14.0,
    "end_velocity_error_g0_deg_per_s": 45.0,
    "end_position_error_g300_deg": 4.0,
    "end_velocity_error_g300_deg_per_s": 10.0,
    "best_gain": 300.0,
    "largest_gain_without_overshoot": 450.0,
}
PAPER_CASE3 = {"end_position_error_deg": 3.0, "end_velocity_error_deg_per_s": 7.0}


@dataclass(frozen=True)
class StageOutcome:
    """How one stage of :func:`reproduce` went: ``ok`` is false when it raised or when its
    result is not numerically sound (frames not solved, non-finite trajectories)."""

    name: str
    ok: bool
    message: str
    wall_time_s: float
    rate_hz: float | None


@dataclass(frozen=True)
class ReproduceResult:
    """What :func:`reproduce` wrote: the folder, the stages and the compared numbers."""

    path: Path
    stages: tuple[StageOutcome, ...]
    quantities: tuple[Quantity, ...]
    wall_time_s: float

    @property
    def ok(self) -> bool:
        return all(s.ok for s in self.stages)


def _side_mask(model, group: str, side: str = "r") -> np.ndarray:
    return model.group_mask(group) & (np.array(model.muscles.sides) == side)


def _share(so: StaticOptimizationResult, k: int) -> float:
    total = so.force[k].sum()
    return float(100.0 * so.active_force[k].sum() / total) if total > 0 else float("nan")


def case1_quantities(
    plain: StaticOptimizationResult, stable: StableOptimizationResult | None
) -> list[Quantity]:
    """Case 1 numbers: group force peaks, co-activation, force shares, L5-S1 loads."""
    model, t = plain.model, plain.motion.time
    q = []
    for g in ("RA", "EO", "LT", "IL"):
        f = plain.force[:, _side_mask(model, g)].sum(axis=1)
        k = int(np.argmax(f))
        q += [
            Quantity(
                f"case1.peak_force_{g}_N",
                f"peak {g} force (right side), no constraint",
                "N",
                PAPER_CASE1[f"peak_force_{g}_N"],
                float(f[k]),
            ),
            Quantity(
                f"case1.peak_force_{g}_time_s",
                f"time of the peak {g} force",
                "s",
                PAPER_CASE1[f"peak_force_{g}_time_s"],
                float(t[k]),
            ),
        ]
    if stable is not None:
        st = stable.stable
        for g in ("LT", "IL"):
            mask = _side_mask(model, g)
            q.append(
                Quantity(
                    f"case1.stable_added_force_{g}_start_N",
                    f"{g} force added by the constraint at t = 0 (right side)",
                    "N",
                    PAPER_CASE1[f"stable_added_force_{g}_start_N"],
                    float(st.force[0, mask].sum() - plain.force[0, mask].sum()),
                )
            )
        for g in ("LT", "IL"):
            added = group_mean_activation(model, stable.coactivation, (g,))
            q.append(
                Quantity(
                    f"case1.coactivation_{g}_start_percent",
                    f"{g} co-activation at t = 0 (PCSA-weighted group mean)",
                    "%",
                    PAPER_CASE1[f"coactivation_{g}_start_percent"],
                    float(100.0 * added[0]),
                )
            )
        q.append(
            Quantity(
                "case1.active_share_start_plain_percent",
                "active share of the total muscle force at t = 0, no constraint",
                "%",
                PAPER_CASE1["active_share_start_plain_percent"],
                _share(plain, 0),
            )
        )
        q.append(
            Quantity(
                "case1.active_share_start_stable_percent",
                "active share at t = 0 with the constraint",
                "%",
                PAPER_CASE1["active_share_start_stable_percent"],
                _share(st, 0),
            )
        )
    q.append(
        Quantity(
            "case1.passive_share_end_percent",
            "passive share of the total muscle force at the end, no constraint",
            "%",
            PAPER_CASE1["passive_share_end_percent"],
            100.0 - _share(plain, t.size - 1),
        )
    )
    # Phases of the movement: acceleration while the muscles must flex the trunk, braking
    # once the required moment turns extensor (about 0.36 s), as in the paper's Fig. 2b.
    flexor = moment_to_clinical(plain.frames.required_moment_T)[:, 2]
    turn = np.flatnonzero((flexor[:-1] > 0) & (flexor[1:] <= 0))
    accel = np.arange(t.size) <= (turn[0] if turn.size else t.size // 2)
    c = plain.joint_load.compression
    for phase, mask in (("acceleration", accel), ("braking", ~accel)):
        k = int(np.flatnonzero(mask)[np.argmax(c[mask])])
        q += [
            Quantity(
                f"case1.compression_peak_{phase}_N",
                f"peak L5-S1 compression, {phase} phase",
                "N",
                PAPER_CASE1[f"compression_peak_{phase}_N"],
                float(c[k]),
            ),
            Quantity(
                f"case1.compression_peak_{phase}_time_s",
                f"its time ({phase} phase)",
                "s",
                PAPER_CASE1[f"compression_peak_{phase}_time_s"],
                float(t[k]),
            ),
        ]
    shear = np.abs(plain.joint_load.shear_anterior)
    k = int(np.flatnonzero(accel)[np.argmax(shear[accel])])
    k_all = int(np.argmax(shear))
    q += [
        Quantity(
            "case1.shear_peak_acceleration_N",
            "peak |anterior shear| at L5-S1, acceleration phase",
            "N",
            PAPER_CASE1["shear_peak_acceleration_N"],
            float(shear[k]),
            note=f"largest over the movement: {shear[k_all]:.0f} N at {t[k_all]:.2f} s",
        ),
        Quantity(
            "case1.shear_peak_acceleration_time_s",
            "its time",
            "s",
            PAPER_CASE1["shear_peak_acceleration_time_s"],
            float(t[k]),
        ),
    ]
    return q


def table2_quantities(study: qstudy_mod.QStudyResult) -> list[Quantity]:
    """Every Table II cell (percent of the movement time, printed eq. 5) and the sign
    pattern of each q."""
    table = study.table(reading="time", geometric=False)
    q = []
    for i, qv in enumerate(study.q_values):
        paper = study.paper_row(qv)
        for j, p in enumerate(study.percents):
            q.append(
                Quantity(
                    f"table2.q{qv:g}.p{p:g}",
                    f"max Re eig(A), q = {qv:g}, {p:g} % of the movement time, no constraint",
                    "1/s",
                    None if paper is None else paper[j],
                    float(table[i, j]),
                )
            )
        q.append(
            Quantity(
                f"table2.q{qv:g}.sign_pattern",
                f"sign pattern (- stable), q = {qv:g}",
                "",
                None if paper is None else qstudy_mod.sign_pattern(paper),
                qstudy_mod.sign_pattern(table[i]),
            )
        )
    return q


def _row(table: dict, gain: float) -> int | None:
    hits = np.flatnonzero(np.isclose(table["gain"], gain))
    return int(hits[0]) if hits.size else None


def case2_quantities(run: ScenarioRun) -> list[Quantity]:
    """Case 2 numbers from the gain sweep: end errors at g = 0 and 300, the best g, and
    the largest g before the errors overshoot."""
    sw = run.forward.sweep if run.forward is not None else None
    if sw is None:
        return []
    table = {**sw.parameters, **measures_to_report(sw.measures)}
    q = []
    for g in (0.0, 300.0):
        i = _row(table, g)
        for what, unit in (("position", "deg"), ("velocity", "deg_per_s")):
            key = f"end_{what}_error_g{g:g}_{unit}"
            q.append(
                Quantity(
                    f"case2.{key}",
                    f"{what} error at the end of the movement, g = {g:g}",
                    unit.replace("_per_", "/"),
                    PAPER_CASE2[key],
                    None if i is None else float(table[f"end_{what}_error_{unit}"][i]),
                )
            )
    gains = np.asarray(table["gain"])
    best = float(gains[np.argmin(table["mean_position_error_deg"])])
    others = ", ".join(
        f"{label} at g = {gains[np.argmin(table[col])]:g}"
        for label, col in (
            ("end position", "end_position_error_deg"),
            ("mean velocity", "mean_velocity_error_deg_per_s"),
            ("end velocity", "end_velocity_error_deg_per_s"),
        )
    )
    q.append(
        Quantity(
            "case2.best_gain",
            "g with the smallest mean position error",
            "-",
            PAPER_CASE2["best_gain"],
            best,
            note=f"smallest {others}",
        )
    )
    order = np.argsort(gains, kind="stable")
    over = table["overshoot_deg"][order] > OVERSHOOT_THRESHOLD_DEG
    first = int(np.argmax(over)) if over.any() else None
    last_ok = (
        float(gains[order][-1])
        if first is None
        else (float(gains[order][first - 1]) if first > 0 else None)
    )
    q.append(
        Quantity(
            "case2.largest_gain_without_overshoot",
            f"largest swept g before the position error overshoots "
            f"(> {OVERSHOOT_THRESHOLD_DEG:g} deg to the other side)",
            "-",
            PAPER_CASE2["largest_gain_without_overshoot"],
            last_ok,
            note="paper: overshoot for g > 450",
        )
    )
    peak = sw.group_peak_feedback()
    i = _row(table, 2000.0)
    if i is not None and "RA" in peak:
        q.append(
            Quantity(
                "case2.peak_feedback_RA_g2000",
                "peak RA feedback activation at g = 2000",
                "-",
                None,
                float(peak["RA"][i]),
                note="paper: RA recruited by the reflex",
            )
        )
    return q


def case3_quantities(run: ScenarioRun) -> list[Quantity]:
    """Case 3 end errors and its feedback activation relative to Case 2 (the forward run
    from the unconstrained solution, same pulse and g)."""
    if run.forward is None:
        return []
    st = measures_to_report(run.forward.run.measures())
    q = [
        Quantity(
            "case3.end_position_error_deg",
            "position error at the end, with the constraint",
            "deg",
            PAPER_CASE3["end_position_error_deg"],
            st["end_position_error_deg"],
        ),
        Quantity(
            "case3.end_velocity_error_deg_per_s",
            "velocity error at the end, with the constraint",
            "deg/s",
            PAPER_CASE3["end_velocity_error_deg_per_s"],
            st["end_velocity_error_deg_per_s"],
        ),
    ]
    plain = run.forward.plain
    if plain is not None:
        pl = measures_to_report(plain.measures())
        model = plain.model
        il = model.group_mask("IL")
        ratio_peak = run.forward.run.feedback_activation[:, il].max() / max(
            plain.feedback_activation[:, il].max(), 1e-300
        )
        ratio_sum = run.forward.run.feedback_activation.sum() / max(
            plain.feedback_activation.sum(), 1e-300
        )
        q += [
            Quantity(
                "case3.end_position_error_case2_deg",
                "the same without the constraint (Case 2, same g)",
                "deg",
                PAPER_CASE2["end_position_error_g300_deg"],
                pl["end_position_error_deg"],
            ),
            Quantity(
                "case3.end_velocity_error_case2_deg_per_s",
                "the same without the constraint (Case 2, same g)",
                "deg/s",
                PAPER_CASE2["end_velocity_error_g300_deg_per_s"],
                pl["end_velocity_error_deg_per_s"],
            ),
            Quantity(
                "case3.peak_feedback_IL_ratio",
                "peak IL feedback activation, Case 3 / Case 2",
                "-",
                None,
                float(ratio_peak),
                note="paper: smaller with the constraint (< 1)",
            ),
            Quantity(
                "case3.feedback_integral_ratio",
                "feedback activation summed over muscles and time, Case 3 / Case 2",
                "-",
                None,
                float(ratio_sum),
                note="paper: smaller with the constraint (< 1)",
            ),
        ]
    return q


def _quantities(runs: dict, study) -> list[Quantity]:
    q = []
    if "case1" in runs:
        st = runs.get("case1-stable")
        q += case1_quantities(
            runs["case1"].result,
            st.result
            if st is not None and isinstance(st.result, StableOptimizationResult)
            else None,
        )
    if study is not None:
        q += table2_quantities(study)
    if "case2" in runs:
        q += case2_quantities(runs["case2"])
    if "case3" in runs:
        q += case3_quantities(runs["case3"])
    return q


# --------------------------------------------------------------------------- report


def summary_dict(result: ReproduceResult, started_utc: _dt.datetime) -> dict:
    """``summary.json``: versions, stages, and every compared number under its key."""
    return {
        "spinestab_version": __version__,
        "numpy_version": np.__version__,
        "started_utc": started_utc.astimezone(_dt.UTC).isoformat(timespec="seconds"),
        "wall_time_s": result.wall_time_s,
        "ok": result.ok,
        "stages": {
            s.name: {
                "ok": s.ok,
                "message": s.message,
                "wall_time_s": s.wall_time_s,
                "rate_hz": s.rate_hz,
            }
            for s in result.stages
        },
        "values": {q.key: q.as_dict() for q in result.quantities},
    }


def _fmt(v) -> str:
    if v is None:
        return "–"
    if isinstance(v, str):
        return f"`{v}`"
    a = abs(v)
    return (
        f"{v:.0f}"
        if a >= 100
        else f"{v:.1f}"
        if a >= 10
        else f"{v:.2f}"
        if a >= 0.01 or a == 0
        else f"{v:.1e}"
    )


def _cell(text) -> str:
    """Text for a Markdown table cell: a literal ``|`` would end the cell."""
    return str(text).replace("|", "\\|")


def _table(quantities) -> list[str]:
    lines = [
        "| quantity | unit | paper | ours | ours − paper | note |",
        "|---|---|---|---|---|---|",
    ]
    for q in quantities:
        d = q.difference
        diff = "–" if d is None else (f"{d} cells" if isinstance(q.paper, str) else _fmt(d))
        lines.append(
            f"| {_cell(q.description)} (`{q.key}`) | {_cell(q.unit)} | {_cell(_fmt(q.paper))} "
            f"| {_cell(_fmt(q.ours))} | {_cell(diff)} | {_cell(q.note)} |"
        )
    return lines


_SECTIONS = (
    (
        "case1.",
        "Case 1: feed-forward without and with the stability constraint",
        "Figures: `case1/figures/` (Fig. 2, 3 a/c, 4 a/c, loads), `case1-stable/figures/` "
        "(Fig. 3 a-d, 4 a-d, co-activation).",
    ),
    (
        "table2.",
        "Table II: max Re eig(A) of the unconstrained solution, k = q F / L",
        "Printed eq. 5 (no geometric term), percent of the movement time. All readings and "
        "the geometric variant: `qstudy/table2.md`; Fig. 8: `qstudy/figures/fig8.png`.",
    ),
    (
        "case2.",
        "Case 2: perturbation, no stability constraint, gain sweep",
        "Figures: `case2/figures/fig5_errors.png`, `case2/figures/fig6_feedback.png`; "
        "table: `case2/sweep/sweep.csv`.",
    ),
    (
        "case3.",
        "Case 3: perturbation with the stability constraint, g = 300",
        "Figure: `case3/figures/fig7_case3.png`.",
    ),
)


def report_markdown(result: ReproduceResult, study=None) -> str:
    """``report.md``: stages, then each of the paper's numbers next to ours."""
    lines = [
        "# spinestab reproduction of Zeinali-Davarani et al. (2008)",
        "",
        f"spinestab {__version__}; wall time {result.wall_time_s:.1f} s; "
        f"{'every stage ran' if result.ok else 'SOME STAGES FAILED'}.",
        "",
        "| stage | rate [Hz] | status | time [s] |",
        "|---|---|---|---|",
    ]
    for s in result.stages:
        lines.append(
            f"| `{s.name}` | {s.rate_hz:g} | {'ok' if s.ok else 'FAILED: ' + s.message} "
            f"| {s.wall_time_s:.2f} |"
        )
    lines += [
        "",
        "Paper values: the numbers of its text and Table II. Force of a muscle group: "
        "summed tension of its right-side fascicles; co-activation: PCSA-weighted group "
        "mean of the activation the constraint adds. Model choices and why the numbers "
        "differ: docs/stability.md, docs/feedback.md.",
        "",
    ]
    for prefix, title, where in _SECTIONS:
        qs = [q for q in result.quantities if q.key.startswith(prefix)]
        lines += [f"## {title}", "", where, ""]
        if not qs:
            lines += ["Not available: the stage failed.", ""]
            continue
        if prefix == "table2." and study is not None:
            lines += _table2_grid(study) + [""]
            qs = [q for q in qs if q.key.endswith("sign_pattern")]
        lines += _table(qs) + [""]
    return "\n".join(lines)


def _table2_grid(study) -> list[str]:
    table = study.table(reading="time", geometric=False)
    lines = [
        "Cells: ours (paper).",
        "",
        "| q | " + " | ".join(f"{p:g}%" for p in study.percents) + " |",
        "|---|" + "---|" * len(study.percents),
    ]
    for i, q in enumerate(study.q_values):
        paper = study.paper_row(q)
        lines.append(
            f"| {q:g} | "
            + " | ".join(
                f"{v:.2f}" + (f" ({paper[j]:.2f})" if paper else "") for j, v in enumerate(table[i])
            )
            + " |"
        )
    return lines
