#!/usr/bin/env python
"""The chain's frozen-time state matrix at rest against the one along the motion.

Run from the repository root: ``python scripts/chain_state_matrix_report.py [step]``. The
bundled ``multilevel-case1`` (0 -> 60 deg flexion in 1 s, independent levels, min sum a^2
feed-forward, Bergmark q of the scenario): at every ``step``-th frame (default 50) the
largest real part of the eigenvalues of

* the state matrix at rest that ``spinestab run`` writes (``stability.csv``):
  :func:`spinestab.mechanics.chain_stability.chain_linearization` -- the potential Hessian,
  the fascicles' damping, the mass matrix;
* the open loop along the motion, with every velocity-dependent term (Coriolis and
  gyroscopic forces, the change of the lengthening velocity with the posture, the posture
  dependence of the inertial forces): ``A0`` of
  :func:`spinestab.analysis.chain_motion.chain_motion_loop` without feedback, the zero-gain
  row of ``spinestab stability-map`` at those times.
"""

from __future__ import annotations

import sys

import numpy as np

from spinestab.analysis.chain_loop import chain_reflex_gains
from spinestab.analysis.chain_motion import chain_motion_loop
from spinestab.mechanics.chain import mode_matrix
from spinestab.mechanics.chain_stability import chain_linearization
from spinestab.optimize.chain_static import chain_static_optimization
from spinestab.scenario.chain import build_chain_task, load_chain_scenario


def main() -> None:
    step = int(sys.argv[1]) if len(sys.argv) > 1 else 50
    scenario = load_chain_scenario("multilevel-case1")
    task = build_chain_task(scenario)
    model, mode, qb = task.model, scenario.chain.mode, scenario.chain.bergmark_q
    ff = chain_static_optimization(model, task.q, task.qd, task.qdd, mode=mode)
    frames = np.arange(0, task.motion.n_frames, step)
    rest = chain_linearization(
        model,
        task.q[frames],
        ff.force[frames],
        ff.problems.muscle.dforce_dvelocity(ff.activation)[frames],
        bergmark_q=qb,
        C=mode_matrix(model, mode),
    ).max_real
    loop = chain_motion_loop(
        model,
        task.q,
        task.qd,
        task.qdd,
        ff.activation,
        chain_reflex_gains(model, gain=0.0),
        bergmark_q=qb,
        mode=mode,
        frames=frames,
    )
    moving = np.linalg.eigvals(loop.A0).real.max(axis=1)
    print(f"multilevel-case1 ({mode}, Bergmark q {qb:g}), every {step}th frame")
    print("| t [s] | trunk flexion [deg] | at rest [1/s] | along the motion [1/s] |")
    print("|---|---|---|---|")
    flexion = np.degrees(-task.motion.q[:, 0])
    for k, f in enumerate(frames):
        print(
            f"| {task.motion.time[f]:.2f} | {flexion[f]:.1f} | {rest[k]:+.3f} | {moving[k]:+.3f} |"
        )
    diff = moving - rest
    same = np.sign(moving) == np.sign(rest)
    print(
        f"largest |difference| {np.abs(diff).max():.3f} 1/s at "
        f"{task.motion.time[frames[np.argmax(np.abs(diff))]]:.2f} s; the same sign on "
        f"{int(same.sum())} of {frames.size} frames"
    )


if __name__ == "__main__":
    main()
