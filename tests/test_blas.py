"""BLAS threads: the context that holds them at one, and results that do not depend on them."""

from __future__ import annotations

import os
import subprocess
import sys

from threadpoolctl import threadpool_info

from spinestab.blas import one_blas_thread


def blas_threads() -> list[int]:
    return [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]


def test_one_blas_thread_holds_inside_and_restores_on_leaving():
    before = blas_threads()
    assert before, "numpy's BLAS is not visible to threadpoolctl"
    with one_blas_thread():
        assert blas_threads() == [1] * len(before)
        with one_blas_thread():  # nested
            assert blas_threads() == [1] * len(before)
        assert blas_threads() == [1] * len(before)
    assert blas_threads() == before


#: Every array of a static optimisation and of the stability-constrained pipeline (the
#: eigenvalue criterion with Bergmark's stiffness, 451 frames on the LMI) on the paper's
#: 1001 frames, hashed (numpy's BLAS threads a product of this size).
PROBE = """
import hashlib, dataclasses, numpy as np
import spinestab as ss
from spinestab.mechanics.stability import StiffnessModel
from spinestab.optimize.static import (
    StabilityConstraint, stable_static_optimization, static_optimization,
)

def arrays(obj, seen):
    if isinstance(obj, np.ndarray):
        yield obj
    elif dataclasses.is_dataclass(obj) and id(obj) not in seen:
        seen.add(id(obj))
        for f in dataclasses.fields(obj):
            yield from arrays(getattr(obj, f.name), seen)
    elif isinstance(obj, tuple):
        for x in obj:
            yield from arrays(x, seen)

model = ss.load_model()
task = ss.point_to_point([0, 0, 0], ss.from_clinical_deg([60, 0, 0]), duration=1.0,
                         rate_hz=1000)
h = hashlib.sha256()
n = 0
constraint = StabilityConstraint(
    criterion="eigenvalue", margin=0.0, stiffness=StiffnessModel.paper("bergmark", 10.0)
)
plain = static_optimization(model, task)
stable = stable_static_optimization(model, task, constraint=constraint)
for result in (plain, stable):
    for a in arrays(result, set()):
        if a.dtype.kind == "f":
            h.update(np.ascontiguousarray(a).tobytes())
            n += 1
print(n, h.hexdigest())
"""


def test_static_optimisation_does_not_depend_on_the_blas_threads():
    # One and two threads in real processes (numpy's BLAS reads the setting when it loads).
    env = {k: v for k, v in os.environ.items() if not k.endswith("_NUM_THREADS")}
    out = []
    for threads in ("1", "2"):
        done = subprocess.run(
            [sys.executable, "-c", PROBE],
            env={**env, "OPENBLAS_NUM_THREADS": threads, "MKL_NUM_THREADS": threads},
            capture_output=True,
            text=True,
            timeout=300,
        )
        assert done.returncode == 0, done.stderr
        out.append(done.stdout.split())
    assert int(out[0][0]) > 20  # the arrays of both results were hashed
    assert out[0] == out[1]
