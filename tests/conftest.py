"""Shared fixtures: a tiny hand-checkable model, random muscles and random postures.

The tiny model has four vertical straight-line muscles whose moment arms at upright can
be read off their coordinates (X anterior, Y superior, Z right; see
:mod:`spinestab.conventions`):

==========  ======================  ======================  =============================
name        origin in S [m]         insertion in T [m]      upright moment per N (X, Y, Z)
==========  ======================  ======================  =============================
ext_mid     (-0.05, 0, 0)           (-0.05, 0.30, 0)        (0, 0, +0.05)  extensor
flex_mid    (+0.10, 0, 0)           (+0.10, 0.30, 0)        (0, 0, -0.10)  flexor
lat_l       (-0.02, 0, -0.08)       (-0.02, 0.25, -0.08)    (-0.08, 0, +0.02)
lat_r       (-0.02, 0, +0.08)       (-0.02, 0.25, +0.08)    (+0.08, 0, +0.02)
==========  ======================  ======================  =============================

``trunk48`` is the bundled 48-fascicle set (``spinestab/data/trunk48.csv``), loaded with
:func:`spinestab.io.muscle_table.load_model`; nothing here reads files outside the package.

The numba kernels of the forward engine are compiled (or loaded from numba's cache) once,
at the start of the session (:func:`compiled_kernels`), and the session fails if any test
made them compile a second signature.
"""

from __future__ import annotations

import os
import signal
import weakref
from pathlib import Path

import numpy as np
import pytest
from hypothesis import settings

from spinestab.mechanics.model import ModelSpec, MuscleSet, build_model

TINY_NAMES = ("ext_mid", "flex_mid", "lat_l", "lat_r")
TINY_ORIGIN_S = np.array(
    [[-0.05, 0.0, 0.0], [0.10, 0.0, 0.0], [-0.02, 0.0, -0.08], [-0.02, 0.0, 0.08]]
)
TINY_INSERTION_T = np.array(
    [[-0.05, 0.30, 0.0], [0.10, 0.30, 0.0], [-0.02, 0.25, -0.08], [-0.02, 0.25, 0.08]]
)
TINY_UPRIGHT_LENGTH = np.array([0.30, 0.30, 0.25, 0.25])
TINY_PCSA = np.array([10.0, 8.0, 6.0, 6.0]) * 1e-4  # m^2


def tiny_muscle_set(**changes) -> MuscleSet:
    """The tiny model's muscles, with any field replaced (for validation tests)."""
    fields = dict(
        names=TINY_NAMES,
        groups=("ES", "RA", "QL", "QL"),
        sides=("r", "r", "l", "r"),
        origin_S=TINY_ORIGIN_S.copy(),
        insertion_T=TINY_INSERTION_T.copy(),
        pcsa=TINY_PCSA.copy(),
        optimal_length=TINY_UPRIGHT_LENGTH.copy(),
        passive_slack_length=0.95 * TINY_UPRIGHT_LENGTH,
    )
    fields.update(changes)
    return MuscleSet(**fields)


@pytest.fixture
def tiny_model():
    """Four vertical muscles (see the module docstring), default trunk body and curves."""
    return build_model(ModelSpec(tiny_muscle_set()))


@pytest.fixture(scope="session")
def trunk48():
    """The bundled 48-muscle model with the default trunk body and muscle parameters."""
    from spinestab.io.muscle_table import load_model

    return load_model()


def kernel_signatures() -> dict[str, list]:
    """The compiled signatures of each driver of the forward kernels ({} without numba)."""
    try:
        from spinestab.forward import kernels
    except ImportError:
        return {}
    return {
        kernel.__name__: list(kernel.signatures)
        for kernel in (kernels.integrate_serial, kernels.integrate_parallel)
    }


@pytest.fixture(scope="session", autouse=True)
def compiled_kernels(trunk48):
    """Compile both forward kernels once, before the first test, instead of in whichever
    test simulates first; after the last test, check that each still has one signature
    (every run goes through the one signature the engine's records give)."""
    from spinestab.forward.engine import compile_kernels

    compile_kernels(trunk48, parallel=True)
    yield kernel_signatures()
    for name, signatures in kernel_signatures().items():
        assert len(signatures) == 1, f"{name} was compiled for {len(signatures)} signatures"


@pytest.fixture
def strict_fp():
    """Run a test with floating-point overflow, 0/0 and division by zero raised.

    Underflow to zero is harmless here (e.g. a product with a 1e-200 angle) and ignored.
    """
    with np.errstate(all="raise", under="ignore"):
        yield


def random_muscles(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``n`` random straight-line muscles: origins on the pelvis, insertions on the trunk.

    Origins lie in a box below/around the joint, insertions 0.1-0.4 m above it, so every
    line is at least a few centimetres from the joint centre and has a moment arm.
    """
    origin = rng.uniform([-0.12, -0.10, -0.15], [0.12, 0.02, 0.15], size=(n, 3))
    insertion = rng.uniform([-0.12, 0.10, -0.15], [0.12, 0.40, 0.15], size=(n, 3))
    return origin, insertion


def random_postures(rng: np.random.Generator, n: int, max_deg: float = 60.0) -> np.ndarray:
    """``n`` random 3-D postures [rad], each angle within +-max_deg (away from gimbal lock)."""
    return np.deg2rad(rng.uniform(-max_deg, max_deg, size=(n, 3)))


@pytest.fixture
def rng():
    return np.random.default_rng(20080101)


# Property tests draw the same examples on every run, so the suite is reproducible (a
# failure found once is found again); new examples come from changing the settings here.
settings.register_profile("spinestab", derandomize=True)
settings.load_profile("spinestab")


def tree(folder) -> dict[str, bytes]:
    """Every file below ``folder`` with its bytes (folders as empty markers): compare two
    calls to see that nothing was written, removed or changed."""
    out = {}
    for root, dirs, files in os.walk(folder):
        for d in dirs:
            out[str(Path(root, d).relative_to(folder)) + "/"] = b""
        for f in files:
            out[str(Path(root, f).relative_to(folder))] = Path(root, f).read_bytes()
    return out


def drop_in_weakref_callback(callback) -> None:
    """Run ``callback(ref)`` as a weakref callback: Python prints an exception raised there
    and drops it, as it does a signal's exception whose handler ran in one."""

    class _Obj:
        pass

    obj = _Obj()
    ref = weakref.ref(obj, callback)
    del obj
    assert ref() is None


def raise_interrupt(ref) -> None:
    """A weakref callback raising KeyboardInterrupt (as any code Ctrl-C meets can)."""
    raise KeyboardInterrupt


@pytest.fixture(autouse=True, scope="session")
def _no_opensim_log_file():
    """OpenSim writes ./opensim.log unless told not to; the suite leaves no files behind."""
    try:
        import opensim
    except ImportError:
        yield
        return
    opensim.Logger.removeFileSink()
    yield


@pytest.fixture(autouse=True, scope="session")
def _sigint_reaches_children():
    """The interruption tests send SIGINT to real spinestab processes. Started as a
    background job of a non-interactive shell (``nohup pytest &``), this process inherits
    SIGINT ignored, and so would every child, whose Python then leaves it ignored: here a
    handler is installed for the session, which exec resets to the default in each child."""
    previous = signal.getsignal(signal.SIGINT)
    if previous == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    if previous == signal.SIG_IGN:
        signal.signal(signal.SIGINT, previous)
