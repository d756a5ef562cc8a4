"""Benchmark: the C allocator's top pad (spinestab.allocator) on the paths users run.

Run ``python benchmarks/bench_allocator.py [PAIRS]`` (default 3). Each pair runs two fresh
processes back to back, one with spinestab's top pad (the default) and one with
``SPINESTAB_MALLOC_TOP_PAD=0`` (glibc's own trimming); each process times, in CPU time and
best of several repeats, the whole ``static_optimization`` and the whole
``stable_static_optimization`` (the paper's eigenvalue criterion, Bergmark q = 10) of the
paper's task (0 -> 60 deg flexion in 1 s, 1001 frames), checks that both give the same
activations as the other process, and reports its peak resident memory. Printed: every
pair, then the medians and their ratios.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

CHILD = r"""
import json, os, resource, sys, time
for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[var] = "1"
import hashlib
import numpy as np
import spinestab as ss
from spinestab.allocator import TOP_PAD_SET
from spinestab.mechanics import stability
from spinestab.optimize.static import StabilityConstraint, stable_static_optimization

model = ss.load_model()
task = ss.point_to_point([0, 0, 0], ss.from_clinical_deg([60, 0, 0]), duration=1.0, rate_hz=1000)
constraint = StabilityConstraint(
    criterion="eigenvalue", margin=0.0, stiffness=stability.StiffnessModel.paper("bergmark", 10.0)
)

def best(call, repeats):
    out, t = None, float("inf")
    for _ in range(repeats):
        t0 = time.process_time()
        out = call()
        t = min(t, time.process_time() - t0)
    return out, t / task.n_frames

plain, t_plain = best(lambda: ss.static_optimization(model, task), 20)
stable, t_stable = best(lambda: stable_static_optimization(model, task, constraint=constraint), 5)
digest = hashlib.sha256(plain.activation.tobytes() + stable.stable.activation.tobytes())
print(json.dumps({
    "pad": TOP_PAD_SET, "static_us": t_plain * 1e6, "stable_ms": t_stable * 1e3,
    "rss_MB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    "digest": digest.hexdigest(),
}))
"""


def run(pad: bool) -> dict:
    env = dict(os.environ)
    if not pad:
        env["SPINESTAB_MALLOC_TOP_PAD"] = "0"
    else:
        env.pop("SPINESTAB_MALLOC_TOP_PAD", None)
    done = subprocess.run(
        [sys.executable, "-c", CHILD], env=env, check=True, capture_output=True, text=True
    )
    return json.loads(done.stdout.strip().splitlines()[-1])


def median(values):
    values = sorted(values)
    return values[len(values) // 2]


def main(pairs: int) -> None:
    rows = []
    for _ in range(pairs):
        with_pad, without = run(True), run(False)
        if with_pad["digest"] != without["digest"]:
            raise SystemExit("the activations differ between the two processes")
        rows.append((with_pad, without))
        print(
            f"pad set={with_pad['pad']}: static {with_pad['static_us']:6.2f} us/frame, "
            f"constrained {with_pad['stable_ms']:.4f} ms/frame, peak {with_pad['rss_MB']:.0f} MB"
            f" | glibc's trimming: {without['static_us']:6.2f} us/frame, "
            f"{without['stable_ms']:.4f} ms/frame, peak {without['rss_MB']:.0f} MB; "
            f"load {os.getloadavg()[0]:.1f}"
        )
    s_pad, s_none = (median([r[i]["static_us"] for r in rows]) for i in (0, 1))
    c_pad, c_none = (median([r[i]["stable_ms"] for r in rows]) for i in (0, 1))
    print(
        f"medians: static optimisation {s_pad:.2f} against {s_none:.2f} us/frame "
        f"({s_none / s_pad:.2f}x); constrained pipeline {c_pad:.4f} against {c_none:.4f} "
        f"ms/frame ({c_none / c_pad:.2f}x); activations identical in every pair"
    )


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 3)
