"""jaxbio: differentiable biomechanics of the human body in JAX."""

from . import anthropometry, forceplates, natural, signals
from ._xla import compiler_options
from .dynamics import (
    InverseDynamicsResult,
    bias_forces,
    forward_dynamics,
    inverse_dynamics,
    joint_centres,
    joint_reactions,
    mass_matrix,
    quasi_static,
)
from .inverse_kinematics import CoordinateTasks, IKResult
from .io import load_mjcf, load_osim, read_c3d
from .joints import AbstractJoint, Ball, CustomJoint, Free, Hinge, Slide
from .kinematics import (
    Kinematics,
    body_jacobian,
    center_of_mass,
    center_of_mass_motion,
    centroidal_inertia,
    com_jacobian,
    forward_kinematics,
    marker_jacobian,
    marker_positions,
    marker_velocity_jacobian,
)
from .loads import ExternalLoads
from .skeleton import Skeleton
from .trials import PlateRecord, Trial

__all__ = [
    "AbstractJoint",
    "CoordinateTasks",
    "IKResult",
    "InverseDynamicsResult",
    "Kinematics",
    "bias_forces",
    "body_jacobian",
    "center_of_mass",
    "center_of_mass_motion",
    "centroidal_inertia",
    "com_jacobian",
    "compiler_options",
    "forward_dynamics",
    "forward_kinematics",
    "inverse_dynamics",
    "joint_centres",
    "joint_reactions",
    "load_mjcf",
    "load_osim",
    "read_c3d",
    "anthropometry",
    "forceplates",
    "natural",
    "signals",
    "marker_jacobian",
    "marker_velocity_jacobian",
    "marker_positions",
    "mass_matrix",
    "quasi_static",
    "Ball",
    "CustomJoint",
    "ExternalLoads",
    "Free",
    "Hinge",
    "PlateRecord",
    "Skeleton",
    "Slide",
    "Trial",
]
