"""What the data determine of the mass distribution: the whole body's CoM and inertia.

The CoM trajectory and the linear momentum balance cannot tell apart the masses of jointed
segments: a mass moved from a segment to its parent, placed at the joint centre, leaves the
whole-body CoM unchanged in every posture (the base-parameter property of floating-base
inertial identification). What they determine is the whole body's CoM as a function of the
posture, and the angular momentum balance adds, more weakly, the whole body's inertia about its
CoM (the centroidal inertia). These are the quantities of a model that balance, jump and
somersault analyses use, so they are what an identification is judged by where the single
masses are not identifiable.

:func:`whole_body` gives both for a skeleton over a batch's recorded postures,
:func:`whole_body_se` their standard errors from the identified parameters' covariance (the
delta method through :meth:`ParamMap.to_skeleton`), :func:`whole_body_prior_sd` how far the
tables' priors alone let them move. Both come from one :func:`whole_body_jacobian` and
:func:`propagate_sd`, which a caller that wants both uses directly.
"""

import jax
import numpy as np
from jax.flatten_util import ravel_pytree
from jaxtyping import Array, Float

from ..kinematics import centroidal_inertia_from_poses
from ..skeleton import Skeleton
from .losses import BodyMotion
from .params import ParamMap


def whole_body(
    skel: Skeleton, motion: BodyMotion
) -> tuple[Float[Array, "... 3"], Float[Array, "... 3 3"]]:
    """Whole-body CoM [m] and centroidal inertia [kg m^2] of ``skel`` in given poses.

    World axes; ``motion`` has any leading axes, e.g. (trial, frame) of
    :attr:`TrialBatch.motion`.
    """
    return centroidal_inertia_from_poses(motion.R, motion.p, skel.mass, skel.com, skel.inertia)


def whole_body_jacobian(
    param_map: ParamMap, base_skel: Skeleton, theta: dict, motion: BodyMotion
) -> tuple[np.ndarray, np.ndarray]:
    """Derivatives of :func:`whole_body` in the flattened ``theta["body"]``.

    Args:
        param_map: the map the parameters were identified with; it must not free joint
            centres or axes (the poses of ``motion`` are then those of every candidate model).
        base_skel: the skeleton given to the map.
        theta: the parameters at which to differentiate.
        motion: the poses, leading axes as in :func:`whole_body`.

    Returns:
        (d CoM (..., 3, n_g), d inertia (..., 3, 3, n_g)).
    """
    if param_map.changes_kinematics:
        raise ValueError(
            "whole_body: `param_map` frees joint centres or axes, so the poses of `motion` "
            "depend on the parameters; expected a map of inertial parameters only"
        )
    g0, unravel = ravel_pytree(theta["body"])

    def f(g):
        skel = param_map.to_skeleton({"body": unravel(g), "trial": theta["trial"]}, base_skel)
        return whole_body(skel, motion)

    Jc, JI = jax.jit(jax.jacfwd(f))(g0)
    return np.asarray(Jc), np.asarray(JI)


def propagate_sd(J, cov, *, name: str = "cov") -> np.ndarray:
    """``sqrt(diag(J cov J^T))`` over the last axis of ``J`` (..., n).

    NaN for a covariance that is not finite.
    """
    J = np.asarray(J)
    cov = np.asarray(cov, float)
    n = J.shape[-1]
    if cov.shape != (n, n):
        raise ValueError(f"`{name}` must be ({n}, {n}) for these parameters, got {cov.shape}")
    if not np.all(np.isfinite(cov)):
        return np.full(J.shape[:-1], np.nan)
    var = np.einsum("...i,ij,...j->...", J, cov, J)
    return np.sqrt(np.maximum(var, 0.0))


def prior_cov(param_map: ParamMap, base_skel: Skeleton, theta: dict) -> np.ndarray:
    """Prior covariance of the flattened ``theta["body"]``.

    The pseudo-inverse of the Gauss-Newton matrix of the standardised
    :meth:`ParamMap.prior_residuals`, at ``theta``.
    """
    g0, unravel = ravel_pytree(theta["body"])

    def r(g):
        return param_map.prior_residuals({"body": unravel(g), "trial": theta["trial"]}, base_skel)

    Jp = np.asarray(jax.jit(jax.jacfwd(r))(g0), float)
    return np.linalg.pinv(Jp.T @ Jp, hermitian=True)


def whole_body_se(
    param_map: ParamMap,
    base_skel: Skeleton,
    theta: dict,
    global_cov,
    motion: BodyMotion,
) -> tuple[np.ndarray, np.ndarray]:
    """Standard errors of :func:`whole_body` for the identified parameters ``theta``.

    Args:
        param_map: the map the parameters were identified with (no free joint centres or
            axes, see :func:`whole_body_jacobian`).
        base_skel: the skeleton given to the map.
        theta: the identified parameters.
        global_cov: covariance of the flattened ``theta["body"]``
            (:attr:`Uncertainty.global_cov`), (n_g, n_g).
        motion: the poses, leading axes as in :func:`whole_body`.

    Returns:
        (SE of the CoM (..., 3) [m], SE of each inertia entry (..., 3, 3) [kg m^2]); NaN where
        the covariance is not finite.
    """
    Jc, JI = whole_body_jacobian(param_map, base_skel, theta, motion)
    return (
        propagate_sd(Jc, global_cov, name="global_cov"),
        propagate_sd(JI, global_cov, name="global_cov"),
    )


def whole_body_prior_sd(
    param_map: ParamMap, base_skel: Skeleton, theta: dict, motion: BodyMotion
) -> tuple[np.ndarray, np.ndarray]:
    """Prior SDs of :func:`whole_body`: how far the tables' priors let the whole body move.

    The prior covariance (:func:`prior_cov`, linearised at ``theta``) is propagated like
    :func:`whole_body_se`. An identified whole-body CoM many prior SDs from the tables' means
    the data ask for a mass distribution that subjects do not have: a model or kinematic
    error the masses absorb.

    Returns:
        (prior SD of the CoM (..., 3) [m], of each inertia entry (..., 3, 3) [kg m^2]).
    """
    Jc, JI = whole_body_jacobian(param_map, base_skel, theta, motion)
    C = prior_cov(param_map, base_skel, theta)
    return propagate_sd(Jc, C), propagate_sd(JI, C)
