"""Model validation, immutability and Model.replace."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from conftest import TINY_PCSA, TINY_UPRIGHT_LENGTH, tiny_muscle_set
from spinestab.conventions import GRAVITY
from spinestab.mechanics.model import ModelSpec, MuscleParameters, TrunkBody, build_model


def build(muscles=None, **kw):
    return build_model(ModelSpec(muscles if muscles is not None else tiny_muscle_set(), **kw))


def with_row(field, i, value):
    arr = np.array(getattr(tiny_muscle_set(), field), dtype=float)
    arr[i] = value
    return tiny_muscle_set(**{field: arr})


# ------------------------------------------------------------------ valid model


def test_tiny_model_builds_with_documented_defaults(tiny_model):
    assert tiny_model.n_muscles == 4
    assert tiny_model.body.mass * GRAVITY == pytest.approx(350.0, rel=1e-15)
    np.testing.assert_array_equal(tiny_model.body.com_T, [0.0, 0.35, 0.0])
    # f_max = 0.55 MPa x PCSA: 10 cm^2 -> 550 N.
    np.testing.assert_allclose(tiny_model.f_max, 0.55e6 * TINY_PCSA, rtol=1e-15)
    assert tiny_model.f_max[0] == pytest.approx(550.0, rel=1e-12)
    assert tiny_model.group_names == ("ES", "RA", "QL")
    np.testing.assert_array_equal(tiny_model.group_mask("QL"), [False, False, True, True])
    assert tiny_model.muscle_index("lat_r") == 3


def test_unknown_muscle_or_group_is_a_key_error(tiny_model):
    with pytest.raises(KeyError, match="no muscle named 'psoas'"):
        tiny_model.muscle_index("psoas")
    with pytest.raises(KeyError, match="no muscle group 'PS'"):
        tiny_model.group_mask("PS")


# ------------------------------------------------------------------ validation errors


@pytest.mark.parametrize(
    "muscles, match",
    [
        (tiny_muscle_set(names=("a", "b", "a", "c")), r"'a': duplicate name \(rows 0 and 2\)"),
        (tiny_muscle_set(names=("a", "", "b", "c")), "muscle 1: empty name"),
        (tiny_muscle_set(groups=("ES", "RA", "QL")), "groups has 3 entries for 4 names"),
        (with_row("pcsa", 1, 0.0), "'flex_mid': pcsa must be a finite number > 0"),
        (with_row("pcsa", 2, -1e-4), "'lat_l': pcsa must be a finite number > 0"),
        (with_row("pcsa", 0, np.nan), "'ext_mid': pcsa must be a finite number > 0"),
        (
            with_row("optimal_length", 3, np.inf),
            "'lat_r': optimal_length must be a finite number > 0",
        ),
        (
            with_row("passive_slack_length", 0, 0.0),
            "passive_slack_length must be a finite number > 0",
        ),
        (with_row("origin_S", 2, [np.nan, 0.0, 0.0]), "'lat_l': origin_S must be finite"),
        (with_row("insertion_T", 1, [0.1, np.inf, 0.0]), "'flex_mid': insertion_T must be finite"),
        (with_row("insertion_T", 0, [-0.05, 0.0, 0.0]), "'ext_mid': origin equals insertion"),
        # O = (0, -0.1, 0), I = (0, 0.2, 0): the line is the Y axis, through the joint centre.
        (
            tiny_muscle_set(
                origin_S=np.vstack([[0.0, -0.1, 0.0], tiny_muscle_set().origin_S[1:]]),
                insertion_T=np.vstack([[0.0, 0.2, 0.0], tiny_muscle_set().insertion_T[1:]]),
            ),
            "'ext_mid': its line passes through the L5-S1 joint centre",
        ),
        (tiny_muscle_set(pcsa=TINY_PCSA[:3]), r"expected shape \(4,\)"),
        (
            tiny_muscle_set(
                names=(),
                groups=(),
                sides=(),
                origin_S=np.zeros((0, 3)),
                insertion_T=np.zeros((0, 3)),
                pcsa=np.zeros(0),
                optimal_length=np.zeros(0),
                passive_slack_length=np.zeros(0),
            ),
            "no muscles",
        ),
    ],
    ids=[
        "duplicate",
        "empty-name",
        "groups-length",
        "pcsa-zero",
        "pcsa-negative",
        "pcsa-nan",
        "lopt-inf",
        "slack-zero",
        "origin-nan",
        "insertion-inf",
        "zero-length",
        "through-joint",
        "pcsa-shape",
        "no-muscles",
    ],
)
def test_invalid_muscles_are_rejected(muscles, match):
    with pytest.raises(ValueError, match=match):
        build(muscles)


def test_line_through_joint_centre_off_axis_is_rejected():
    """O = (0.1, -0.1, 0.05) and I = (-0.2, 0.2, -0.1) = -2 O: collinear with the joint centre."""
    o = np.array([0.1, -0.1, 0.05])
    m = tiny_muscle_set(
        origin_S=np.vstack([o, tiny_muscle_set().origin_S[1:]]),
        insertion_T=np.vstack([-2 * o, tiny_muscle_set().insertion_T[1:]]),
    )
    with pytest.raises(ValueError, match="passes through the L5-S1 joint centre"):
        build(m)


@pytest.mark.parametrize(
    "body, match",
    [
        (TrunkBody(mass=0.0), "mass must be a finite number > 0"),
        (TrunkBody(mass=np.nan), "mass must be a finite number > 0"),
        (TrunkBody(com_T=np.array([0.0, np.nan, 0.0])), "com_T must be finite"),
        (TrunkBody(inertia_T=np.diag([5.5, 0.3, -5.3])), "inertia_T must be positive definite"),
        (TrunkBody(inertia_T=np.diag([5.5, 0.0, 5.3])), "inertia_T must be positive definite"),
        # Symmetric with positive diagonal but an eigenvalue of 1 - 2 = -1.
        (
            TrunkBody(inertia_T=np.array([[1.0, 2.0, 0.0], [2.0, 1.0, 0.0], [0.0, 0.0, 1.0]])),
            "inertia_T must be positive definite",
        ),
        (
            TrunkBody(inertia_T=np.array([[5.5, 0.1, 0.0], [0.0, 0.3, 0.0], [0.0, 0.0, 5.3]])),
            "inertia_T must be symmetric",
        ),
        (TrunkBody(inertia_T=np.eye(2)), r"expected shape \(3, 3\)"),
    ],
)
def test_invalid_body_is_rejected(body, match):
    with pytest.raises(ValueError, match=match):
        build(body=body)


@pytest.mark.parametrize(
    "params, match",
    [
        (MuscleParameters(specific_tension=0.0), "specific_tension must be a finite number > 0"),
        (MuscleParameters(active_shape=-0.45), "active_shape must be a finite number > 0"),
        (MuscleParameters(max_velocity=np.inf), "max_velocity must be a finite number > 0"),
        (MuscleParameters(flen=1.0), "flen must be > 1"),
    ],
)
def test_invalid_params_are_rejected(params, match):
    with pytest.raises(ValueError, match=match):
        build(params=params)


# ------------------------------------------------------------------ immutability


def test_model_arrays_are_read_only(tiny_model):
    arrays = [
        tiny_model.muscles.origin_S,
        tiny_model.muscles.insertion_T,
        tiny_model.muscles.pcsa,
        tiny_model.muscles.optimal_length,
        tiny_model.muscles.passive_slack_length,
        tiny_model.body.com_T,
        tiny_model.body.inertia_T,
    ]
    for arr in arrays:
        assert not arr.flags.writeable
        with pytest.raises(ValueError, match="read-only"):
            arr[0] = 1.0


def model_arrays(obj, path="model"):
    """(path, array) of every array of a model and of its parts, recursively."""
    if dataclasses.is_dataclass(obj):
        return [
            found
            for f in dataclasses.fields(obj)
            for found in model_arrays(getattr(obj, f.name), f"{path}.{f.name}")
        ]
    if isinstance(obj, tuple):
        return [found for i, x in enumerate(obj) for found in model_arrays(x, f"{path}[{i}]")]
    return [(path, obj)] if isinstance(obj, np.ndarray) else []


def test_a_pickled_model_arrives_with_read_only_arrays(tiny_model):
    """Pickle does not keep numpy's write flag: a model sent to a worker or a compile child
    must arrive immutable too (and with the numba types of the sender's)."""
    import pickle

    from spinestab.io.christophy import load_christophy_chain

    chains = [load_christophy_chain(passive=p).model for p in ("linear", "nonlinear")]
    for model in (tiny_model, *chains):
        copy = pickle.loads(pickle.dumps(model))
        arrays = model_arrays(copy)
        assert len(arrays) == len(model_arrays(model)) >= 7
        assert [p for p, a in arrays if a.flags.writeable] == []
        for (p, a), (_, b) in zip(arrays, model_arrays(model)):
            np.testing.assert_array_equal(a, b, err_msg=p)


@pytest.mark.parametrize(
    "obj, attr", [("model", "body"), ("muscles", "pcsa"), ("body", "mass"), ("params", "flen")]
)
def test_model_and_parts_are_frozen(tiny_model, obj, attr):
    target = {
        "model": tiny_model,
        "muscles": tiny_model.muscles,
        "body": tiny_model.body,
        "params": tiny_model.params,
    }[obj]
    with pytest.raises(dataclasses.FrozenInstanceError):
        setattr(target, attr, None)


def test_build_model_copies_its_inputs():
    """Editing the arrays of the spec after building must not reach the model."""
    origin = tiny_muscle_set().origin_S.copy()
    pcsa = TINY_PCSA.copy()
    model = build(tiny_muscle_set(origin_S=origin, pcsa=pcsa))
    origin[0, 0] = 9.0
    pcsa[0] = 9.0
    assert model.muscles.origin_S[0, 0] == -0.05
    assert model.muscles.pcsa[0] == TINY_PCSA[0]


# ------------------------------------------------------------------ replace


def test_replace_rebuilds_with_new_values(tiny_model):
    heavier = tiny_model.replace(body={"mass": 40.0})
    assert heavier.body.mass == 40.0
    assert tiny_model.body.mass == pytest.approx(350.0 / GRAVITY)  # original untouched
    assert not heavier.body.inertia_T.flags.writeable
    stronger = tiny_model.replace(params={"specific_tension": 1.0e6})
    np.testing.assert_allclose(stronger.f_max, 1.0e6 * TINY_PCSA, rtol=1e-15)


def test_replace_accepts_whole_parts(tiny_model):
    new = tiny_model.replace(muscles=tiny_muscle_set(optimal_length=1.1 * TINY_UPRIGHT_LENGTH))
    np.testing.assert_allclose(new.muscles.optimal_length, 1.1 * TINY_UPRIGHT_LENGTH)
    assert not new.muscles.optimal_length.flags.writeable


@pytest.mark.parametrize(
    "changes, match",
    [
        (dict(body={"mass": -1.0}), "mass must be a finite number > 0"),
        (dict(body={"inertia_T": np.diag([1.0, -1.0, 1.0])}), "positive definite"),
        (dict(params={"flen": 0.5}), "flen must be > 1"),
        (dict(muscles=tiny_muscle_set(names=("x", "x", "y", "z"))), "duplicate name"),
    ],
)
def test_replace_validates(tiny_model, changes, match):
    with pytest.raises(ValueError, match=match):
        tiny_model.replace(**changes)


def test_replace_rejects_unknown_fields(tiny_model):
    with pytest.raises(TypeError, match="unknown Model fields"):
        tiny_model.replace(gravity=9.81)
    with pytest.raises(TypeError):
        tiny_model.replace(body={"weight": 350.0})
