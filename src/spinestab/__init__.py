"""spinestab: 3-D trunk dynamics about L5-S1 and its stability.

The public API in a notebook::

    import spinestab as ss
    model = ss.load_model()
    target = ss.from_clinical_deg([60, 0, 0])
    task = ss.point_to_point([0, 0, 0], target, duration=1.0, rate_hz=1000)
    so = ss.static_optimization(model, task)
"""

# First: sets the C allocator's top pad (spinestab.allocator; glibc only, the same results).
import spinestab.allocator  # noqa: F401, I001  (isort: first)
import importlib
from typing import TYPE_CHECKING, Any

from spinestab.version import __version__

# The names of the public API by the module that defines them. They are imported on first
# access (PEP 562), so that ``import spinestab`` -- and the ``spinestab`` command, whose
# ``reproduce`` starts compiling the forward kernels as early as it can -- loads only what
# is used; ``from spinestab import X`` and ``spinestab.X`` work as usual.
_EXPORTS: dict[str, tuple[str, ...]] = {
    "spinestab.analysis.loop": ("DelayedLoop", "delayed_loop"),
    "spinestab.analysis.maps": ("abscissa_map", "critical_gains"),
    "spinestab.analysis.spectrum": ("DelaySystem", "rightmost_roots"),
    "spinestab.conventions": ("from_clinical_deg", "moment_to_clinical", "to_clinical_deg"),
    "spinestab.errors": ("InputError",),
    "spinestab.forward.engine": ("IntegratorOptions",),
    "spinestab.forward.measures": ("ErrorMeasures",),
    "spinestab.forward.perturbation": ("Perturbation",),
    "spinestab.forward.reflex": ("ReflexGains", "reflex_gains"),
    "spinestab.forward.simulate": ("SimulationResult", "simulate"),
    "spinestab.io.muscle_table": ("load_model",),
    "spinestab.io.osim": ("write_osim",),
    "spinestab.io.osim_import": ("read_osim_muscles",),
    "spinestab.io.storage": ("read_storage", "write_storage"),
    "spinestab.mechanics.capacity": ("moment_capacity",),
    "spinestab.mechanics.dynamics": ("joint_load", "required_muscle_moment"),
    "spinestab.mechanics.loads": ("HeldMass", "Loads", "PointForce"),
    "spinestab.mechanics.model": (
        "Model",
        "ModelSpec",
        "MuscleParameters",
        "MuscleSet",
        "TrunkBody",
        "build_model",
    ),
    "spinestab.mechanics.motion": ("Motion", "from_samples", "point_to_point"),
    "spinestab.mechanics.problem": ("evaluate_motion", "frame_problems"),
    "spinestab.mechanics.stability": ("StiffnessModel", "linearize", "linearize_posture"),
    "spinestab.mechanics.subject": ("Subject", "scale_model"),
    "spinestab.optimize.static": ("StaticOptimizationResult", "static_optimization"),
    "spinestab.status": ("Status",),
}

if TYPE_CHECKING:  # the same names, for type checkers and the import contract
    from spinestab.analysis.loop import DelayedLoop, delayed_loop
    from spinestab.analysis.maps import abscissa_map, critical_gains
    from spinestab.analysis.spectrum import DelaySystem, rightmost_roots
    from spinestab.conventions import from_clinical_deg, moment_to_clinical, to_clinical_deg
    from spinestab.errors import InputError
    from spinestab.forward.engine import IntegratorOptions
    from spinestab.forward.measures import ErrorMeasures
    from spinestab.forward.perturbation import Perturbation
    from spinestab.forward.reflex import ReflexGains, reflex_gains
    from spinestab.forward.simulate import SimulationResult, simulate
    from spinestab.io.muscle_table import load_model
    from spinestab.io.osim import write_osim
    from spinestab.io.osim_import import read_osim_muscles
    from spinestab.io.storage import read_storage, write_storage
    from spinestab.mechanics.capacity import moment_capacity
    from spinestab.mechanics.dynamics import joint_load, required_muscle_moment
    from spinestab.mechanics.loads import HeldMass, Loads, PointForce
    from spinestab.mechanics.model import (
        Model,
        ModelSpec,
        MuscleParameters,
        MuscleSet,
        TrunkBody,
        build_model,
    )
    from spinestab.mechanics.motion import Motion, from_samples, point_to_point
    from spinestab.mechanics.problem import evaluate_motion, frame_problems
    from spinestab.mechanics.stability import StiffnessModel, linearize, linearize_posture
    from spinestab.mechanics.subject import Subject, scale_model
    from spinestab.optimize.static import StaticOptimizationResult, static_optimization
    from spinestab.status import Status

_MODULE_OF = {name: module for module, names in _EXPORTS.items() for name in names}

__all__ = [
    "__version__",
    "InputError",
    "Model",
    "ModelSpec",
    "Motion",
    "MuscleParameters",
    "MuscleSet",
    "ErrorMeasures",
    "IntegratorOptions",
    "Perturbation",
    "ReflexGains",
    "SimulationResult",
    "Status",
    "reflex_gains",
    "simulate",
    "StaticOptimizationResult",
    "StiffnessModel",
    "TrunkBody",
    "build_model",
    "evaluate_motion",
    "frame_problems",
    "from_clinical_deg",
    "from_samples",
    "joint_load",
    "linearize",
    "linearize_posture",
    "load_model",
    "moment_capacity",
    "moment_to_clinical",
    "point_to_point",
    "required_muscle_moment",
    "static_optimization",
    "to_clinical_deg",
    "DelayedLoop",
    "DelaySystem",
    "abscissa_map",
    "critical_gains",
    "delayed_loop",
    "rightmost_roots",
    # OpenSim files
    "read_osim_muscles",
    "read_storage",
    "write_osim",
    "write_storage",
    "HeldMass",
    "Loads",
    "PointForce",
    "Subject",
    "scale_model",
]


def __getattr__(name: str) -> Any:
    module = _MODULE_OF.get(name)
    if module is None:  # a subpackage or module read as an attribute, e.g. spinestab.plot
        try:
            return importlib.import_module(f"{__name__}.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"{__name__}.{name}":
                raise  # the module exists but needs something missing
            raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value  # later accesses find it without this function
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
