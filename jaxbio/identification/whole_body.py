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
tables' priors alone let them move.
"""

import jax
import jax.numpy as jnp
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


def _propagate(param_map, base_skel, theta, cov, motion, who):
    """``sqrt(diag(G cov G^T))``, ``G`` the derivative of :func:`whole_body` in ``theta``.

    ``cov`` is a matrix over the flattened ``theta["body"]`` or a function of (its flat
    values, the unravel function) that returns one.
    """
    if param_map.changes_kinematics:
        raise ValueError(
            f"{who}: `param_map` frees joint centres or axes, so the poses of `motion` depend "
            "on the parameters; expected a map of inertial parameters only"
        )
    g0, unravel = ravel_pytree(theta["body"])
    cov = np.asarray(cov(g0, unravel) if callable(cov) else cov, float)
    if cov.shape != (g0.size, g0.size):
        raise ValueError(
            f"{who}: `global_cov` must be ({g0.size}, {g0.size}) for these parameters, "
            f"got {cov.shape}"
        )

    def f(g):
        skel = param_map.to_skeleton({"body": unravel(g), "trial": theta["trial"]}, base_skel)
        return whole_body(skel, motion)

    Jc, JI = jax.jit(jax.jacfwd(f))(g0)
    if not np.all(np.isfinite(cov)):
        return np.full(np.shape(Jc)[:-1], np.nan), np.full(np.shape(JI)[:-1], np.nan)
    C = jnp.asarray(cov, g0.dtype)
    var = lambda J: jnp.einsum("...i,ij,...j->...", J, C, J)  # noqa: E731
    return (
        np.sqrt(np.maximum(np.asarray(var(Jc)), 0.0)),
        np.sqrt(np.maximum(np.asarray(var(JI)), 0.0)),
    )


def whole_body_se(
    param_map: ParamMap,
    base_skel: Skeleton,
    theta: dict,
    global_cov,
    motion: BodyMotion,
) -> tuple[np.ndarray, np.ndarray]:
    """Standard errors of :func:`whole_body` for the identified parameters ``theta``.

    Args:
        param_map: the map the parameters were identified with; it must not free joint
            centres or axes (the poses of ``motion`` are then those of every candidate model).
        base_skel: the skeleton given to the map.
        theta: the identified parameters.
        global_cov: covariance of the flattened ``theta["body"]``
            (:attr:`Uncertainty.global_cov`), (n_g, n_g).
        motion: the poses, leading axes as in :func:`whole_body`.

    Returns:
        (SE of the CoM (..., 3) [m], SE of each inertia entry (..., 3, 3) [kg m^2]); NaN where
        the covariance is not finite.
    """
    return _propagate(param_map, base_skel, theta, global_cov, motion, "whole_body_se")


def whole_body_prior_sd(
    param_map: ParamMap, base_skel: Skeleton, theta: dict, motion: BodyMotion
) -> tuple[np.ndarray, np.ndarray]:
    """Prior SDs of :func:`whole_body`: how far the tables' priors let the whole body move.

    The prior covariance of the flattened ``theta["body"]`` is the pseudo-inverse of the
    prior residuals' Gauss-Newton matrix (:meth:`ParamMap.prior_residuals` are standardised),
    linearised at ``theta``, and it is propagated like :func:`whole_body_se`. An identified
    whole-body CoM many prior SDs from the tables' means the data ask for a mass distribution
    that subjects do not have: a model or kinematic error the masses absorb.

    Returns:
        (prior SD of the CoM (..., 3) [m], of each inertia entry (..., 3, 3) [kg m^2]).
    """

    def prior_cov(g0, unravel):
        def r(g):
            return param_map.prior_residuals(
                {"body": unravel(g), "trial": theta["trial"]}, base_skel
            )

        Jp = np.asarray(jax.jit(jax.jacfwd(r))(g0), float)
        return np.linalg.pinv(Jp.T @ Jp, hermitian=True)

    return _propagate(param_map, base_skel, theta, prior_cov, motion, "whole_body_prior_sd")
