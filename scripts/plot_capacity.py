"""Active and passive extension/flexion moment capacity of the bundled set vs flexion angle.

``python scripts/plot_capacity.py [OUT.png]`` (default ``docs/figures/capacity.png``) draws,
for static sagittal postures from 0 to 60 deg of flexion, the largest extension and flexion
moments the muscles can produce (all helpful muscles fully active, isometric) split into
active and passive parts, next to the extension moment the paper's movement needs at the
same angle (inverse dynamics of 0 -> 60 deg in 1 s, braking phase included). Near 55 deg the
need exceeds the isometric capacity; the movement is still feasible because the extensors
lengthen while braking, and eccentric force exceeds isometric force (Thelen f_V up to 1.4).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

import spinestab.io.muscle_table as sio
from spinestab.conventions import (
    from_clinical_deg,
    moment_from_clinical,
    moment_to_clinical,
    to_clinical_deg,
)
from spinestab.mechanics import capacity, motion, problem


def main(argv: list[str]) -> int:
    out = (
        Path(argv[0]) if argv else Path(__file__).resolve().parents[1] / "docs/figures/capacity.png"
    )
    model = sio.load_model()
    flexion_deg = np.linspace(0.0, 60.0, 61)
    zero = np.zeros_like(flexion_deg)
    q = from_clinical_deg(np.column_stack([flexion_deg, zero, zero]))
    flexion_dir = moment_from_clinical([0.0, 0.0, 1.0])  # a unit flexion moment, T
    cap = capacity.moment_capacity(model, capacity.static_postures(q), flexion_dir)
    task = motion.point_to_point(
        [0, 0, 0], from_clinical_deg([60, 0, 0]), duration=1.0, rate_hz=1000
    )
    need = problem.evaluate_motion(model, task, second_derivatives=False).required_moment_T
    need_flexion = moment_to_clinical(need)[:, 2]
    task_deg = to_clinical_deg(task.q)[:, 0]

    fig = Figure(figsize=(7, 4.5))
    ax = fig.add_subplot()
    ax.plot(flexion_deg, -cap.min_total, "k-", label="extension capacity (active + passive)")
    ax.plot(flexion_deg, -cap.active_min, "k--", label="extension capacity, active part")
    ax.plot(flexion_deg, -cap.passive, "k:", label="passive extension moment")
    ax.plot(flexion_deg, cap.max_total, "b-", label="flexion capacity (active + passive)")
    ax.plot(task_deg, -need_flexion, "r-", label="extension moment needed (0-60 deg in 1 s)")
    ax.set_xlabel("flexion [deg]")
    ax.set_ylabel("moment [N m]")
    ax.set_title("Bundled trunk48 set: isometric moment capacity vs flexion")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=120)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
