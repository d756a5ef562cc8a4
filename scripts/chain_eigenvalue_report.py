#!/usr/bin/env python
"""The chain's recruitment under the paper's eigenvalue criterion along the paper's Case 1.

Run from the repository root: ``python scripts/chain_eigenvalue_report.py [rate_hz]``. The
task of the bundled ``multilevel-case1`` (0 -> 60 deg flexion in 1 s, Bergmark q 10) at
``rate_hz`` (default 100), in both kinematic modes: the recruitment of
:func:`spinestab.analysis.chain_eigenvalue.chain_eigenvalue_optimization` (decay 0, i.e.
``max Re eig A <= -1e-3 1/s``; energy-LMI margin 0), its statuses and sources, its cost
against the plain and the certified energy recruitment, and its wall time.
"""

from __future__ import annotations

import dataclasses
import sys
import time

import numpy as np

from spinestab.analysis.chain_eigenvalue import SOURCES, chain_eigenvalue_optimization
from spinestab.forked import machine_cores
from spinestab.mechanics.chain import LEVELS
from spinestab.scenario.chain import build_chain_task, load_chain_scenario
from spinestab.scenario.sections import PointToPointMotion
from spinestab.status import Status


def main(rate_hz: float) -> None:
    scenario = load_chain_scenario("multilevel-case1")
    motion = scenario.motion
    assert isinstance(motion, PointToPointMotion)
    scenario = dataclasses.replace(scenario, motion=dataclasses.replace(motion, rate_hz=rate_hz))
    task = build_chain_task(scenario)
    t = task.motion.time
    for mode in ("independent", "rhythm"):
        t0 = time.perf_counter()
        r = chain_eigenvalue_optimization(
            task.model,
            task.q,
            task.qd,
            task.qdd,
            bergmark_q=10.0,
            mode=mode,
            consecutive=True,
            processes=machine_cores(),
        )
        wall = time.perf_counter() - t0
        plain = np.sum(np.clip(r.certified.plain.a, 0.0, 1.0) ** 2, axis=1)
        counts = ", ".join(f"{v} {k}" for k, v in Status.counts(r.status).items() if v)
        sources = ", ".join(f"{int(np.sum(r.source == s))} {s}" for s in SOURCES)
        print(f"{mode}, {t.size} frames at {rate_hz:g} Hz: {wall:.1f} s wall")
        print(f"  statuses: {counts}; activations from {sources}")
        slsqp = r.source == "slsqp"
        if slsqp.any():
            ratio = r.objective[slsqp] / r.certified.objective[slsqp]
            print(
                f"  SLSQP frames: sum a^2 {ratio.min():.3f}-{ratio.max():.3f} x the certified "
                f"energy optimum (median {np.median(ratio):.3f}); iterations "
                f"{r.slsqp_iterations.min()}-{r.slsqp_iterations.max()}"
            )
        added = r.objective - plain
        k = int(np.argmax(added))
        print(
            f"  largest added sum a^2 {added[k]:.4g} at {t[k]:.2f} s "
            f"(certified energy optimum there {r.certified.objective[k] - plain[k]:.4g})"
        )
        print(
            f"  largest real part: plain {r.plain_abscissa.max():+.3f}, energy LMI "
            f"{r.lmi_abscissa.max():+.3f}, eigenvalue criterion {r.abscissa.max():+.3f} 1/s"
        )
        peaks = ", ".join(
            f"{LEVELS[j]} {r.loads.compression[:, j].max():.0f}" for j in range(len(LEVELS))
        )
        print(f"  peak compressions [N]: {peaks}")
        for f in np.flatnonzero(~r.meets_criterion):
            print("  " + r.report([f])[0])
        rows = np.searchsorted(t, np.arange(0.0, 1.0001, 0.1))
        print("  t [s]  | plain | energy LMI | eigenvalue: sum a^2, max Re eig [1/s], source")
        for f in rows:
            print(
                f"  {t[f]:.1f}  | {plain[f]:.4f} {r.plain_abscissa[f]:+.3f} | "
                f"{r.certified.objective[f]:.4f} {r.lmi_abscissa[f]:+.3f} | "
                f"{r.objective[f]:.4f} {r.abscissa[f]:+.3f} {r.source[f]}"
            )


if __name__ == "__main__":
    main(float(sys.argv[1]) if len(sys.argv) > 1 else 100.0)
