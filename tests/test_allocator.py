"""The C allocator's top pad (spinestab.allocator): set on glibc, off on request, and the
same numbers either way (real processes: the pad is a property of the process)."""

from __future__ import annotations

import os
import platform
import subprocess
import sys

import pytest

from spinestab import allocator

GLIBC = platform.system() == "Linux" and platform.libc_ver()[0] == "glibc"

CHILD = """
import hashlib, numpy as np, spinestab as ss
from spinestab.allocator import TOP_PAD_SET
task = ss.point_to_point([0, 0, 0], ss.from_clinical_deg([40, 10, 0]), duration=0.5, rate_hz=200)
so = ss.static_optimization(ss.load_model(), task)
data = so.activation.tobytes() + so.joint_load.compression.tobytes()
print(TOP_PAD_SET, hashlib.sha256(data).hexdigest())
"""


def _child(**env) -> list[str]:
    done = subprocess.run(
        [sys.executable, "-c", CHILD],
        env={**os.environ, **env},
        capture_output=True,
        text=True,
        check=True,
        timeout=300,
    )
    return done.stdout.split()


@pytest.mark.skipif(not GLIBC, reason="the pad is a glibc setting")
def test_the_pad_is_set_on_import_and_left_alone_on_request():
    assert allocator.TOP_PAD_SET
    padded = _child()
    plain = _child(SPINESTAB_MALLOC_TOP_PAD="0")
    assert padded[0] == "True" and plain[0] == "False"
    assert padded[1] == plain[1]  # the same activations and loads, bit for bit


def test_bad_or_zero_pads_set_nothing(monkeypatch):
    assert not allocator.set_top_pad(0)
    monkeypatch.setenv("SPINESTAB_MALLOC_TOP_PAD", "64MB")
    assert not allocator.set_top_pad()
    monkeypatch.setenv("SPINESTAB_MALLOC_TOP_PAD", "0")
    assert not allocator.set_top_pad()
    if GLIBC:
        monkeypatch.setenv("SPINESTAB_MALLOC_TOP_PAD", str(allocator.DEFAULT_TOP_PAD))
        assert allocator.set_top_pad()
