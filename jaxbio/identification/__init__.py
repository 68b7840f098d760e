"""Identification of segment masses, CoMs, joint centres and the medial-lateral ground reaction.

Gradient-based identification (the somersault paper's CoM-trajectory optimisation, and the
over-determinate kinematics of the whole-body vibration paper used for joint centres): a
:class:`ParamMap` says which Skeleton numbers are free, a :class:`Loss` combines weighted terms
(CoM trajectory, root residuals, markers, priors, smoothness) on a :class:`TrialBatch`, and
:func:`fit` minimises it and returns a :class:`Solution` with a status flag and Gauss-Newton
uncertainty.
"""

from . import ik
from .evidence import select_smoothing, smoothing_evidence
from .fit import RESULTS, AdamLBFGS, LevenbergMarquardt, Solution, fit
from .losses import (
    AbstractTerm,
    BodyMotion,
    CoMTrajectory,
    Loss,
    MarkerError,
    Prior,
    RootResidual,
    Smoothness,
    TrialBatch,
    ar_whitening,
    body_motion,
    bspline_basis,
    default_loss,
    force_com,
    integrate_com,
    make_batch,
    momentum_residual,
    prewhiten,
    segment_com,
    with_motion,
)
from .params import ParamMap, TrialParams, param_map
from .registration import register_markers
from .uncertainty import Uncertainty, gauss_newton, two_step_trial_cov
from .whole_body import whole_body, whole_body_prior_sd, whole_body_se

__all__ = [
    "RESULTS",
    "AbstractTerm",
    "AdamLBFGS",
    "BodyMotion",
    "CoMTrajectory",
    "LevenbergMarquardt",
    "Loss",
    "MarkerError",
    "ParamMap",
    "Prior",
    "RootResidual",
    "Smoothness",
    "Solution",
    "TrialBatch",
    "TrialParams",
    "Uncertainty",
    "ar_whitening",
    "body_motion",
    "bspline_basis",
    "default_loss",
    "fit",
    "force_com",
    "gauss_newton",
    "ik",
    "integrate_com",
    "make_batch",
    "momentum_residual",
    "param_map",
    "prewhiten",
    "register_markers",
    "segment_com",
    "select_smoothing",
    "smoothing_evidence",
    "two_step_trial_cov",
    "whole_body",
    "whole_body_prior_sd",
    "whole_body_se",
    "with_motion",
]
