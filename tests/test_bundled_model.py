"""Group-level anatomical actions of the bundled set over the paper's range of motion."""

from __future__ import annotations

import numpy as np
import pytest

import spinestab as ss
from spinestab.mechanics.capacity import static_postures

FLEXION_DEG = np.linspace(0.0, 60.0, 13)
#: Groups and their sagittal action; IO is checked without IO56, the portion that the paper
#: itself reports acting as an extensor (Zeinali-Davarani 2008 §III).
FLEXOR_GROUPS = ("RA", "EO", "IO")
EXTENSOR_GROUPS = ("LT", "IL", "LD", "PL")
EXTENSOR_PORTIONS = ("IO56",)
#: Every group except psoas (whose pelvic-brim line is close to the joint axis) bends its
#: own side; QL and PS are lateral benders first.
LATERAL_GROUPS = ("RA", "EO", "IO", "LT", "IL", "LD", "PL", "PS", "QL")


@pytest.fixture(scope="module")
def arms():
    model = ss.load_model()
    zero = np.zeros_like(FLEXION_DEG)
    q = ss.from_clinical_deg(np.column_stack([FLEXION_DEG, zero, zero]))
    frames = ss.evaluate_motion(model, static_postures(q), second_derivatives=False)
    # Clinical moment arms: (lateral bend right, axial left, flexion) per unit tension.
    return model, ss.moment_to_clinical(frames.moment_arm_T)


def _group_arm(model, arms, group, side, axis):
    names = model.muscles.names
    mask = np.array(
        [
            g == group and s == side and n.rsplit("_", 1)[0] not in EXTENSOR_PORTIONS
            for g, s, n in zip(model.muscles.groups, model.muscles.sides, names)
        ]
    )
    w = model.muscles.pcsa[mask]
    return arms[:, mask, axis] @ w / w.sum()


@pytest.mark.parametrize("side", ["r", "l"])
@pytest.mark.parametrize("group", FLEXOR_GROUPS + EXTENSOR_GROUPS)
def test_group_keeps_its_sagittal_action_over_0_to_60_deg(arms, group, side):
    model, arm = arms
    flex = _group_arm(model, arm, group, side, axis=2)
    if group in FLEXOR_GROUPS:
        assert np.all(flex > 0), f"{group}_{side} flexion moment arm [m]: {flex}"
    else:
        assert np.all(flex < 0), f"{group}_{side} flexion moment arm [m]: {flex}"


@pytest.mark.parametrize("side", ["r", "l"])
@pytest.mark.parametrize("group", LATERAL_GROUPS)
def test_group_bends_to_its_own_side_over_0_to_60_deg(arms, group, side):
    model, arm = arms
    lateral = _group_arm(model, arm, group, side, axis=0)
    sign = 1.0 if side == "r" else -1.0
    assert np.all(sign * lateral > 0), f"{group}_{side} lateral moment arm [m]: {lateral}"


def test_io56_is_the_extensor_portion(arms):
    model, arm = arms
    i = model.muscle_index("IO56_r")
    assert np.all(arm[:, i, 2] < 0)
