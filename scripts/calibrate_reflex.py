"""Calibration of the reflex activation factor c on the paper's Case 2 (and Case 3 at g = 300).

Prints, for c = 1 (SI, NOTES §1) and the default c (spinestab.forward.reflex.ACTIVATION_PER_RATE),
the end and mean position/velocity errors and the overshoot at each gain of the paper, and
Case 3 (stability-constrained feed-forward, Bergmark q = 10, margin 1 N·m/rad) next to
Case 2 at g = 300. Run: ``python scripts/calibrate_reflex.py``.
"""

from __future__ import annotations

import spinestab as ss
from spinestab.forward.perturbation import Perturbation
from spinestab.forward.reflex import ACTIVATION_PER_RATE, reflex_gains
from spinestab.forward.simulate import simulate
from spinestab.forward.sweep import SweepSpec, sweep
from spinestab.mechanics.stability import StiffnessModel
from spinestab.optimize.static import StabilityConstraint, stable_static_optimization

GAINS = (0, 100, 200, 300, 450, 600, 1000, 2000)


def main() -> None:
    model = ss.load_model()
    task = ss.point_to_point(
        [0, 0, 0], ss.from_clinical_deg([60, 0, 0]), duration=1.0, rate_hz=1000
    )
    so = ss.static_optimization(model, task)
    for c in (1.0, ACTIVATION_PER_RATE):
        spec = SweepSpec(gain=GAINS, reflex=reflex_gains(model, gain=1.0, activation_per_rate=c))
        res = sweep(model, so, spec)
        t = res.table()
        e = res.measures.in_degrees()
        print(f"\nCase 2, c = {c:g}")
        print(
            "   g | end deg | end deg/s | mean deg | mean deg/s | overshoot deg | peak a_fb IL | RA"
        )
        for i in range(len(res)):
            print(
                f"{t['gain'][i]:4.0f} | {e['end_position_error_deg'][i]:7.2f} | "
                f"{e['end_velocity_error_deg_per_s'][i]:9.2f} | "
                f"{e['mean_position_error_deg'][i]:8.2f} | "
                f"{e['mean_velocity_error_deg_per_s'][i]:10.2f} | {e['overshoot_deg'][i]:13.2f} | "
                f"{t['peak_feedback_IL'][i]:12.3f} | {t['peak_feedback_RA'][i]:.3f}"
            )
    # The feed-forward of the bundled case3 / case1-stable scenarios (preset "paper").
    st = stable_static_optimization(
        model,
        task,
        constraint=StabilityConstraint(
            criterion="eigenvalue", margin=0.0, stiffness=StiffnessModel.paper("bergmark", 10.0)
        ),
    )
    print("\nCase 3 vs Case 2, g = 300, default c")
    kw = dict(reflex=reflex_gains(model, gain=300.0), perturbation=Perturbation.paper())
    for name, ff in (("Case 2 (plain)", so), ("Case 3 (stable)", st.stable)):
        r = simulate(model, ff, **kw)
        m = r.measures_deg()
        fb = r.feedback_activation
        print(
            f"{name}: end {m['end_position_error_deg']:.2f} deg, "
            f"{m['end_velocity_error_deg_per_s']:.2f} deg/s; "
            f"mean {m['mean_position_error_deg']:.2f} deg, "
            f"{m['mean_velocity_error_deg_per_s']:.2f} deg/s; "
            f"peak a_fb IL {fb[:, model.group_mask('IL')].max():.4f}, "
            f"RA {fb[:, model.group_mask('RA')].max():.2e}; "
            f"integral of a_fb over muscles {fb.sum() * 1e-3:.3f} s"
        )
    drift = simulate(model, so).measures_deg()
    print(
        f"\nDrift, g = 0, no perturbation: end {drift['end_position_error_deg']:.4f} deg, "
        f"{drift['end_velocity_error_deg_per_s']:.4f} deg/s"
    )


if __name__ == "__main__":
    main()
