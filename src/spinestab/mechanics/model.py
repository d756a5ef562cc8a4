"""The immutable trunk model: muscles, rigid trunk body and muscle-model parameters.

``ModelSpec`` is plain, editable data in SI units; :func:`build_model` validates it and
returns a frozen :class:`Model` whose arrays are read-only. A model is never mutated:
use :meth:`Model.replace` (which rebuilds and re-validates) to change a parameter.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from spinestab.conventions import GRAVITY

#: Number of generalised coordinates (3-DOF ball joint at L5-S1).
N_DOF = 3


def name_index(names: tuple[str, ...], name: str) -> int:
    """Row index of the muscle called ``name`` in ``names`` (KeyError naming the known ones)."""
    try:
        return names.index(name)
    except ValueError:
        raise KeyError(f"no muscle named {name!r}; known: {', '.join(names)}") from None


def group_mask(groups: tuple[str, ...], group: str) -> np.ndarray:
    """Boolean mask of the muscles whose group is ``group`` (KeyError naming the known ones)."""
    mask = np.array([g == group for g in groups])
    if not mask.any():
        known = ", ".join(dict.fromkeys(groups))
        raise KeyError(f"no muscle group {group!r}; known: {known}")
    return mask


def _frozen(x, shape=None, dtype=float) -> np.ndarray:
    """A read-only copy of x (checked against ``shape`` when given)."""
    arr = np.array(x, dtype=dtype, copy=True)
    if shape is not None and arr.shape != shape:
        raise ValueError(f"expected shape {shape}, got {arr.shape}")
    arr.setflags(write=False)
    return arr


class ReadOnlyArrays:
    """Base of the immutable classes that hold arrays: an unpickled instance's arrays are
    read-only again. Pickle does not keep numpy's write flag, so without it a model sent to
    another process (a Dask worker, a compile child) would arrive with writeable arrays:
    mutable, and another numba type, for which the compiled kernels are compiled again
    rather than loaded from the cache its sender wrote."""

    def __setstate__(self, state: dict) -> None:
        for value in state.values():
            for item in value if isinstance(value, tuple) else (value,):
                if isinstance(item, np.ndarray):
                    item.setflags(write=False)
        self.__dict__.update(state)


@dataclass(frozen=True)
class MuscleSet(ReadOnlyArrays):
    """Straight-line muscle fascicles; the row order is canonical.

    Attributes
    ----------
    names, groups, sides : tuple of str, length n_muscles
        Unique muscle names, anatomical group (e.g. ``"RA"``) and side (``"l"``/``"r"``).
    origin_S : ndarray, shape (n_muscles, 3)
        Pelvis-side attachment O in frame S. [m]
    insertion_T : ndarray, shape (n_muscles, 3)
        Trunk-side attachment I in frame T. [m]
    pcsa : ndarray, shape (n_muscles,)
        Physiological cross-sectional area. [m^2]
    optimal_length : ndarray, shape (n_muscles,)
        Musculotendon length at which active force peaks (rigid tendon; also the length
        that normalises velocity and passive strain). [m]
    passive_slack_length : ndarray, shape (n_muscles,)
        Musculotendon length at which passive force starts. [m]
    """

    names: tuple[str, ...]
    groups: tuple[str, ...]
    sides: tuple[str, ...]
    origin_S: np.ndarray
    insertion_T: np.ndarray
    pcsa: np.ndarray
    optimal_length: np.ndarray
    passive_slack_length: np.ndarray

    @property
    def n(self) -> int:
        return len(self.names)


@dataclass(frozen=True)
class TrunkBody(ReadOnlyArrays):
    """The rigid trunk above L5-S1.

    Attributes
    ----------
    mass : float
        Trunk mass lumped at the centre of mass. [kg] Default 350 N / g (paper §II.A).
    com_T : ndarray, shape (3,)
        Centre of mass in T. [m] Default 0.35 m superior to L5-S1 (paper §II.A).
    inertia_T : ndarray, shape (3, 3)
        Inertia tensor about L5-S1 in T axes (X, Y, Z). [kg m^2] The paper gives none;
        the default diag(5.5, 0.3, 5.3) (lateral bending about X, axial rotation about Y,
        flexion about Z) applies de Leva's (1996) trunk radii of gyration (0.328, 0.169,
        0.306 of a 0.532 m trunk) to the 35.7 kg trunk and adds m d^2 by the parallel-axis
        theorem (de Leva P, J Biomech 29:1223-1230, 1996, doi:10.1016/0021-9290(95)00178-6).
    held : tuple of ``(mass [kg], position_T (x, y, z) [m], name)``
        The trunk-frame held masses merged into this body
        (:func:`~spinestab.mechanics.loads.loaded_body`), empty for a body without: the
        record that keeps a mass from being merged twice or left out.
    """

    mass: float = 350.0 / GRAVITY
    com_T: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.35, 0.0]))
    inertia_T: np.ndarray = field(default_factory=lambda: np.diag([5.5, 0.3, 5.3]))
    held: tuple = ()


@dataclass(frozen=True)
class MuscleParameters:
    """Hill-type muscle-model constants shared by all muscles (Thelen 2003 curves).

    Thelen DG (2003) Adjustment of muscle mechanics model parameters to simulate dynamic
    contractions in older adults. J Biomech Eng 125:70-77, doi:10.1115/1.1531112.

    Attributes
    ----------
    specific_tension : float
        Maximum isometric stress sigma_max; f_max = sigma_max * PCSA. [Pa] 0.55 MPa (paper).
    active_shape : float
        Width gamma of the Gaussian active force-length curve. [-] 0.45 (Thelen).
    passive_shape : float
        Exponential shape k_PE of the passive curve. [-] 5.0 (Thelen).
    passive_strain : float
        Passive strain (normalised by the optimal length) at which passive force reaches
        f_max, epsilon_0. [-] 0.6 (Thelen, young adults).
    max_velocity : float
        Maximum shortening velocity in optimal lengths per second. [1/s] 10 (Thelen).
    af : float
        Concentric force-velocity shape factor A_f. [-] 0.25 (Thelen).
    flen : float
        Maximum normalised eccentric force F_len. [-] 1.4 (Thelen 2003; OpenSim uses 1.8).
    """

    specific_tension: float = 0.55e6
    active_shape: float = 0.45
    passive_shape: float = 5.0
    passive_strain: float = 0.6
    max_velocity: float = 10.0
    af: float = 0.25
    flen: float = 1.4


@dataclass(frozen=True)
class Model:
    """A validated, immutable trunk model. Build it with :func:`build_model`."""

    muscles: MuscleSet
    body: TrunkBody
    params: MuscleParameters

    @property
    def n_muscles(self) -> int:
        return self.muscles.n

    @property
    def f_max(self) -> np.ndarray:
        """Maximum isometric force per muscle, shape (n_muscles,). [N]"""
        return self.params.specific_tension * self.muscles.pcsa

    def muscle_index(self, name: str) -> int:
        """Row index of the muscle called ``name``."""
        return name_index(self.muscles.names, name)

    def group_weights(self) -> np.ndarray:
        """PCSA weights of the group means, (n_muscles, n_groups) in :attr:`group_names`
        order: ``activation @ weights`` is each group's PCSA-weighted mean activation."""
        groups = np.array(self.muscles.groups)
        w = np.stack([np.where(groups == g, self.muscles.pcsa, 0.0) for g in self.group_names], 1)
        return w / w.sum(axis=0)

    def group_mask(self, group: str) -> np.ndarray:
        """Boolean mask (n_muscles,) of the muscles in ``group``."""
        return group_mask(self.muscles.groups, group)

    @property
    def group_names(self) -> tuple[str, ...]:
        """Group names in order of first appearance."""
        return tuple(dict.fromkeys(self.muscles.groups))

    def replace(self, **changes) -> Model:
        """A new validated model with ``body``, ``params`` or ``muscles`` replaced.

        Nested fields can be given as dicts, e.g. ``model.replace(body={"mass": 30.0})``.
        """
        kwargs = {}
        for name in ("muscles", "body", "params"):
            value = changes.pop(name, getattr(self, name))
            if isinstance(value, dict):
                value = dataclasses.replace(getattr(self, name), **value)
            kwargs[name] = value
        if changes:
            raise TypeError(
                f"unknown Model fields {sorted(changes)}; allowed: muscles, body, params"
            )
        return build_model(ModelSpec(**kwargs))


@dataclass(frozen=True)
class ModelSpec:
    """Editable model description (SI). :func:`build_model` turns it into a Model."""

    muscles: MuscleSet
    body: TrunkBody = field(default_factory=TrunkBody)
    params: MuscleParameters = field(default_factory=MuscleParameters)


def _check_positive(name: str, value: float, where: str) -> None:
    if not (np.isfinite(value) and value > 0):
        raise ValueError(f"{where}: {name} must be a finite number > 0, got {value!r}")


def _validate_muscles(m: MuscleSet) -> MuscleSet:
    n = len(m.names)
    if n == 0:
        raise ValueError("model has no muscles")
    for label, seq in (("groups", m.groups), ("sides", m.sides)):
        if len(seq) != n:
            raise ValueError(f"muscles: {label} has {len(seq)} entries for {n} names")
    seen: dict[str, int] = {}
    for i, name in enumerate(m.names):
        if not name or not str(name).strip():
            raise ValueError(f"muscle {i}: empty name")
        if name in seen:
            raise ValueError(f"muscle {name!r}: duplicate name (rows {seen[name]} and {i})")
        seen[name] = i
    origin = _frozen(m.origin_S, (n, 3))
    insertion = _frozen(m.insertion_T, (n, 3))
    vectors = {
        "pcsa": m.pcsa,
        "optimal_length": m.optimal_length,
        "passive_slack_length": m.passive_slack_length,
    }
    frozen_vectors = {k: _frozen(v, (n,)) for k, v in vectors.items()}
    # Vectorised checks; the first offending muscle is named (in row order per check).
    for label, arr in (("origin_S", origin), ("insertion_T", insertion)):
        bad = np.flatnonzero(~np.isfinite(arr).all(axis=1))
        if bad.size:
            i = int(bad[0])
            raise ValueError(
                f"muscle {m.names[i]!r}: {label} must be finite, got {arr[i].tolist()}"
            )
    for label, arr in frozen_vectors.items():
        bad = np.flatnonzero(~(np.isfinite(arr) & (arr > 0)))
        if bad.size:
            _check_positive(label, float(arr[bad[0]]), f"muscle {m.names[int(bad[0])]!r}")
    bad = np.flatnonzero(np.linalg.norm(origin - insertion, axis=1) < 1e-6)
    if bad.size:
        i = int(bad[0])
        raise ValueError(
            f"muscle {m.names[i]!r}: origin equals insertion at upright "
            f"({origin[i].tolist()} m); a muscle needs a non-zero length"
        )
    bad = np.flatnonzero(np.linalg.norm(np.cross(insertion, origin - insertion), axis=1) < 1e-9)
    if bad.size:
        raise ValueError(
            f"muscle {m.names[int(bad[0])]!r}: its line passes through the L5-S1 joint centre "
            "at upright, so it has no moment arm about any axis"
        )
    return MuscleSet(
        tuple(map(str, m.names)),
        tuple(map(str, m.groups)),
        tuple(map(str, m.sides)),
        origin,
        insertion,
        **frozen_vectors,
    )


def _validate_body(b: TrunkBody) -> TrunkBody:
    _check_positive("mass", float(b.mass), "trunk body")
    com = _frozen(b.com_T, (3,))
    inertia = _frozen(b.inertia_T, (3, 3))
    if not np.all(np.isfinite(com)):
        raise ValueError(f"trunk body: com_T must be finite, got {com.tolist()}")
    if not np.allclose(inertia, inertia.T, atol=1e-12):
        raise ValueError(f"trunk body: inertia_T must be symmetric, got {inertia.tolist()}")
    eig = np.linalg.eigvalsh(inertia)
    if eig.min() <= 0:
        raise ValueError(
            f"trunk body: inertia_T must be positive definite, eigenvalues {eig.tolist()} kg m^2"
        )
    return TrunkBody(mass=float(b.mass), com_T=com, inertia_T=inertia, held=tuple(b.held))


def _validate_params(p: MuscleParameters) -> MuscleParameters:
    for f in dataclasses.fields(p):
        _check_positive(f.name, float(getattr(p, f.name)), "muscle parameters")
    if p.flen <= 1.0:
        raise ValueError(f"muscle parameters: flen must be > 1, got {p.flen!r}")
    return p


def build_model(spec: ModelSpec) -> Model:
    """Validate ``spec`` and return an immutable :class:`Model`.

    Raises
    ------
    ValueError
        Naming the muscle or body field, the value received and the allowed range.
    """
    return Model(
        muscles=_validate_muscles(spec.muscles),
        body=_validate_body(spec.body),
        params=_validate_params(spec.params),
    )
