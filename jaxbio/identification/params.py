"""Parameter maps: which Skeleton numbers an identification frees, and how they stay physical.

A :class:`ParamMap` turns an unconstrained parameter pytree ``theta`` into a
:class:`jaxbio.Skeleton` (:meth:`ParamMap.to_skeleton`) and into per-trial quantities
(:meth:`ParamMap.trial_params`). ``theta`` is a dict with two parts:

- ``theta["body"]``: parameters shared by every trial (segment masses, CoM offsets, inertias,
  joint centres, marker offsets);
- ``theta["trial"]``: parameters of each trial, every array with a leading trial axis (initial
  whole-body CoM position and velocity, medial-lateral ground-reaction spline coefficients).

How each parameter is kept physical:

- masses: ``m_i = M_free softmax(log m0_i + a_i)`` when the total body mass is fixed (``M_free`` is
  the total less the bodies not freed), else ``m_i = m0_i exp(a_i)``; always positive. The softmax
  is invariant to adding a constant to every ``a_i``; :meth:`ParamMap.prior_residuals` adds one
  residual (the mean of ``a``) that pins this gauge without changing any physical quantity.
- CoM offsets: ``com_param="moment"`` (default) frees the segment's first moment of mass
  ``h = m c``, stored as ``d = h / m0 - c0`` in centimetres (``m0``, ``c0``: base mass and CoM),
  so ``c = m0 (c0 + d) / m``; ``"offset"`` frees ``d = c - c0`` itself. The moment form makes
  the CoM trajectory and the linear-momentum residuals *linear* in the parameters (they depend
  on ``m`` and ``h``, not on ``c``), so Gauss-Newton converges in a few steps even along weakly
  determined directions (a light segment's mass and CoM), where the bilinear ``m c`` of the
  offset form makes a curved valley that damped steps crawl along. Centimetres give all
  parameters similar scales for first-order optimisers.
- inertia: ``"fixed"``, ``"scale"`` (the inertia about the CoM scales with the segment mass: fixed
  radii of gyration), or ``"cholesky"``: a log-Cholesky factor of the second-moment matrix
  ``S = int r r^T dm`` (about the CoM), ``I = tr(S) 1 - S``, which is positive-definite *and*
  satisfies the triangle inequality for any parameter value.
- joint centres: an offset ``d`` (parent frame, metres, stored in cm) of the point where the
  body is jointed to its parent, moved *within both segments*: the body origin moves by ``d`` in
  the parent while the body's own CoM, markers and child joints keep their place relative to the
  body's anatomy (they shift by ``-R0^T d`` in the body frame, ``R0`` the fixed body rotation).
  This is how a joint-centre error shows in practice (landmarks fixed, the joint point
  misplaced), and it leaves the skeleton unchanged at the reference pose.
- joint axes: the axis ``a0`` of a hinge turns to ``a = (a0 + u e1 + v e2) / |...|``, with
  ``e1, e2`` a fixed orthonormal pair normal to ``a0``; ``(u, v)`` (stored in centiradians)
  are the tangents of the tilt, ``atan(|(u, v)|)`` the angle between ``a`` and ``a0``. Only
  hinges that are their body's only joint are freed (a knee, an elbow): in a chain of hinges
  that models a ball joint, turning the axes mostly reparametrises the coordinates.
- marker offsets: metres (stored in cm) added to ``marker_pos``.

Priors (Gaussian, from the base skeleton or tables given as ``prior``) come out of
:meth:`ParamMap.prior_residuals` as standardised residuals ``(value - mean) / sd``.
"""

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from .. import spatial as sp
from ..skeleton import Skeleton

_CM = 0.01  # storage unit of lengths in theta [m]
_CRAD = 0.01  # storage unit of axis tilts in theta [rad]
INERTIA_MODES = ("fixed", "scale", "cholesky")
COM_PARAMS = ("moment", "offset")


class TrialParams(eqx.Module):
    """Per-trial parameters in physical units, leading axis = trial (or none for one trial).

    Attributes:
        com0: whole-body CoM position at the first frame [m], (..., 3).
        vcom0: whole-body CoM velocity at the first frame [m/s], (..., 3).
        ml_coef: medial-lateral force spline coefficients [N], (..., ncontact, nbasis).
    """

    com0: Float[Array, "... 3"]
    vcom0: Float[Array, "... 3"]
    ml_coef: Float[Array, "... ncontact nbasis"]


def _resolve(skel: Skeleton, spec, what: str, *, exclude_root: bool = False) -> tuple[int, ...]:
    """Body indices from ``True`` (all), ``False``/``None`` (none) or a list of names/indices."""
    roots = {i for i, p in enumerate(skel.parent) if p < 0}
    if spec is True or spec == "all":
        idx = range(skel.nbody)
    elif spec is False or spec is None:
        return ()
    elif isinstance(spec, str):
        raise ValueError(
            f"`{what}` must be True, False, 'all' or a list of body names, got {spec!r}"
        )
    else:
        idx = [b if isinstance(b, int) else skel.body_index(b) for b in spec]
    out = tuple(sorted({int(i) for i in idx if not (exclude_root and i in roots)}))
    for i in out:
        if not 0 <= i < skel.nbody:
            raise ValueError(f"`{what}`: body index {i} not in [0, {skel.nbody})")
    return out


class ParamMap(eqx.Module):
    """Which Skeleton parameters are free, their physical parametrisation and their priors.

    Build one with :func:`param_map`. Static fields say which bodies/markers are free (changing
    them retraces); prior means and widths are arrays.

    Attributes:
        mass_bodies: bodies whose mass is free.
        com_bodies: bodies whose CoM offset is free.
        com_axes: body-frame axes of the CoM offset that are free (subset of (0, 1, 2)).
        inertia: ``"fixed"``, ``"scale"`` or ``"cholesky"`` (see module docstring).
        inertia_bodies: bodies with a free inertia (``"cholesky"`` only).
        joint_bodies: bodies whose joint centre (to their parent) is free.
        axis_joints: hinge joints (indices into ``skel.joints``) whose axis is free.
        marker_free: markers whose offset is free.
        ntrial, ncontact, nbasis: sizes of the per-trial parameters.
        trial_state: whether the initial CoM position/velocity of each trial are free.
        total_mass: fixed total body mass [kg], or None for free total mass.
        prior_mass, prior_mass_sd: prior mean/SD of every segment mass [kg], (nbody,).
        prior_com, prior_com_sd: prior mean/SD of every CoM offset [m], (nbody, 3).
        prior_inertia, prior_inertia_sd: prior mean [kg m^2] (nbody, 3, 3) and SD relative
            to the trace/3 of the prior inertia.
        prior_joint_sd: prior SD of joint-centre offsets [m], (nbody, 3).
        prior_marker_sd: prior SD of marker offsets [m].
        axis_basis: the normal pair ``(e1, e2)`` of each free axis, (naxis, 2, 3).
        prior_axis_sd: prior SD of the axis tilts ``(u, v)`` [rad].
        joint_names: names of the skeleton's joints.
    """

    mass_bodies: tuple[int, ...] = eqx.field(static=True)
    com_bodies: tuple[int, ...] = eqx.field(static=True)
    com_axes: tuple[int, ...] = eqx.field(static=True)
    inertia: str = eqx.field(static=True)
    inertia_bodies: tuple[int, ...] = eqx.field(static=True)
    joint_bodies: tuple[int, ...] = eqx.field(static=True)
    marker_free: tuple[int, ...] = eqx.field(static=True)
    ntrial: int = eqx.field(static=True)
    ncontact: int = eqx.field(static=True)
    nbasis: int = eqx.field(static=True)
    trial_state: bool = eqx.field(static=True)
    body_names: tuple[str, ...] = eqx.field(static=True)
    marker_names: tuple[str, ...] = eqx.field(static=True)
    total_mass: Array | None
    prior_mass: Float[Array, " nbody"]
    prior_mass_sd: Float[Array, " nbody"]
    prior_com: Float[Array, "nbody 3"]
    prior_com_sd: Float[Array, "nbody 3"]
    prior_inertia: Float[Array, "nbody 3 3"]
    prior_inertia_sd: Array
    prior_joint_sd: Float[Array, "nbody 3"]
    prior_marker_sd: Array
    com_param: str = eqx.field(static=True, default="moment")
    axis_joints: tuple[int, ...] = eqx.field(static=True, default=())
    joint_names: tuple[str, ...] = eqx.field(static=True, default=())
    axis_basis: Array | None = None
    prior_axis_sd: Array | None = None

    def __check_init__(self):
        if self.inertia not in INERTIA_MODES:
            raise ValueError(f"`inertia` must be one of {INERTIA_MODES}, got {self.inertia!r}")
        if self.com_param not in COM_PARAMS:
            raise ValueError(f"`com_param` must be one of {COM_PARAMS}, got {self.com_param!r}")
        if not set(self.com_axes) <= {0, 1, 2}:
            raise ValueError(f"`com_axes` must be a subset of (0, 1, 2), got {self.com_axes}")

    # ---- structure -----------------------------------------------------------------------
    @property
    def changes_kinematics(self) -> bool:
        """Whether the map changes segment geometry (joint centres or axes).

        Body motion must then be recomputed from ``q`` rather than cached.
        """
        return bool(self.joint_bodies or self.axis_joints)

    @property
    def changes_markers(self) -> bool:
        """Whether marker positions depend on the parameters."""
        return bool(self.joint_bodies or self.axis_joints or self.marker_free)

    def init(self, base_skel: Skeleton, com0=None, vcom0=None) -> dict:
        """Parameters that reproduce ``base_skel`` (plus the given per-trial initial states).

        Args:
            base_skel: the skeleton the parameters are offsets from (e.g. anthropometric
                tables); must be the one later passed to :meth:`to_skeleton`.
            com0: initial CoM position of each trial [m], (ntrial, 3); zeros if None.
            vcom0: initial CoM velocity of each trial [m/s], (ntrial, 3); zeros if None.

        Returns:
            ``theta``: ``{"body": {...}, "trial": {...}}`` of arrays in the skeleton's dtype.
        """
        dt = base_skel.dtype
        body = {}
        if self.mass_bodies:
            body["mass"] = jnp.zeros(len(self.mass_bodies), dt)
        if self.com_bodies and self.com_axes:
            body["com"] = jnp.zeros((len(self.com_bodies), len(self.com_axes)), dt)
        if self.inertia == "cholesky" and self.inertia_bodies:
            body["inertia"] = jnp.stack(
                [_chol_params(_second_moment(base_skel.inertia[i])) for i in self.inertia_bodies]
            ).astype(dt)
        if self.joint_bodies:
            body["joint"] = jnp.zeros((len(self.joint_bodies), 3), dt)
        if self.axis_joints:
            body["axis"] = jnp.zeros((len(self.axis_joints), 2), dt)
        if self.marker_free:
            body["marker"] = jnp.zeros((len(self.marker_free), 3), dt)
        trial = {}
        if self.ntrial:
            if self.trial_state:
                z = jnp.zeros((self.ntrial, 3), dt)
                trial["com0"] = z if com0 is None else jnp.asarray(com0, dt).reshape(-1, 3)
                trial["vcom0"] = z if vcom0 is None else jnp.asarray(vcom0, dt).reshape(-1, 3)
                for k in ("com0", "vcom0"):
                    if trial[k].shape != (self.ntrial, 3):
                        raise ValueError(
                            f"`{k}` must have shape (ntrial, 3) = ({self.ntrial}, 3), got "
                            f"{trial[k].shape}"
                        )
            if self.ncontact and self.nbasis:
                trial["ml"] = jnp.zeros((self.ntrial, self.ncontact, self.nbasis), dt)
        return {"body": body, "trial": trial}

    # ---- theta -> physical ---------------------------------------------------------------
    def masses(self, theta: dict, base_skel: Skeleton) -> Float[Array, " nbody"]:
        """Segment masses [kg] (nbody,)."""
        m = base_skel.mass
        if not self.mass_bodies:
            return m
        idx = jnp.asarray(self.mass_bodies)
        a = theta["body"]["mass"]
        m0 = self.prior_mass[idx]
        if self.total_mass is None:
            mf = m0 * jnp.exp(a)
        else:
            fixed = m.sum() - m[idx].sum()
            mf = (self.total_mass - fixed) * jax.nn.softmax(jnp.log(m0) + a)
        return m.at[idx].set(mf)

    def coms(self, theta: dict, base_skel: Skeleton, mass=None) -> Float[Array, "nbody 3"]:
        """Segment CoM offsets in the *reference* body frame (before joint-centre moves) [m].

        ``mass``: the masses of ``theta`` when the caller has them (else recomputed).
        """
        c = base_skel.com
        if self.com_bodies and self.com_axes:
            idx, ax = jnp.asarray(self.com_bodies), jnp.asarray(self.com_axes)
            cf = c[idx]
            new = cf[:, ax] + theta["body"]["com"] * _CM
            if self.com_param == "moment" and self.mass_bodies:
                # theta holds the first moment m c, in units of the base mass: c = m0 (c0 + d) / m
                m = self.masses(theta, base_skel) if mass is None else mass
                ratio = base_skel.mass[idx] / m[idx]
                new = new * ratio[:, None]
            c = c.at[idx].set(cf.at[:, ax].set(new))
        return c

    def joint_offsets(self, theta: dict, base_skel: Skeleton) -> Float[Array, "nbody 3"]:
        """Joint-centre offsets of every body in its parent frame [m] (zeros where fixed)."""
        d = jnp.zeros((base_skel.nbody, 3), base_skel.dtype)
        if self.joint_bodies:
            d = d.at[jnp.asarray(self.joint_bodies)].set(theta["body"]["joint"] * _CM)
        return d

    def joint_axes(self, theta: dict, base_skel: Skeleton) -> Float[Array, "naxis 3"]:
        """Unit axes of the free hinges (body frame), in ``axis_joints`` order."""
        a0 = jnp.stack([base_skel.joints[j].axis for j in self.axis_joints])
        a0 = a0 / jnp.linalg.norm(a0, axis=-1, keepdims=True)
        t = theta["body"]["axis"] * _CRAD
        a = a0 + jnp.einsum("nk,nki->ni", t, self.axis_basis)
        return a / jnp.linalg.norm(a, axis=-1, keepdims=True)

    def inertias(self, theta: dict, base_skel: Skeleton, mass=None) -> Float[Array, "nbody 3 3"]:
        """Inertia tensors about the CoM in body frame [kg m^2]."""
        J = base_skel.inertia
        if self.inertia == "scale":
            m = self.masses(theta, base_skel) if mass is None else mass
            ratio = jnp.where(
                base_skel.mass > 0, m / jnp.where(base_skel.mass > 0, base_skel.mass, 1), 1
            )
            J = J * ratio[:, None, None]
        elif self.inertia == "cholesky" and self.inertia_bodies:
            S = jax.vmap(_chol_matrix)(theta["body"]["inertia"])
            eye = jnp.eye(3, dtype=S.dtype)
            Jf = jnp.trace(S, axis1=1, axis2=2)[:, None, None] * eye - S
            J = J.at[jnp.asarray(self.inertia_bodies)].set(Jf)
        return J

    def to_skeleton(self, theta: dict, base_skel: Skeleton) -> Skeleton:
        """The Skeleton that ``theta`` describes (written into ``base_skel`` by ``eqx.tree_at``).

        Args:
            theta: parameters (only ``theta["body"]`` is used).
            base_skel: the skeleton given to :meth:`init`.

        Returns:
            A Skeleton with the same topology and the identified numbers.
        """
        m = self.masses(theta, base_skel)
        com = self.coms(theta, base_skel, m)
        J = self.inertias(theta, base_skel, m)
        body_pos = base_skel.body_pos
        marker_pos = base_skel.marker_pos
        if self.joint_bodies:
            d = self.joint_offsets(theta, base_skel)
            R0 = jax.vmap(sp.quat_to_matrix)(base_skel.body_quat)
            # shift of the body's contents in its own frame: -R0^T d
            shift = -jnp.einsum("bji,bj->bi", R0, d)
            body_pos = body_pos + d
            par = np.asarray(base_skel.parent)
            has_par = par >= 0
            child_shift = jnp.where(has_par[:, None], shift[np.where(has_par, par, 0)], 0.0)
            body_pos = body_pos + child_shift
            com = com + shift
            if base_skel.marker_names:
                marker_pos = marker_pos + shift[np.asarray(base_skel.marker_body)]
        if self.marker_free:
            marker_pos = marker_pos.at[jnp.asarray(self.marker_free)].add(
                theta["body"]["marker"] * _CM
            )
        out = eqx.tree_at(
            lambda s: (s.mass, s.com, s.inertia, s.body_pos, s.marker_pos),
            base_skel,
            (m, com, J, body_pos, marker_pos),
        )
        if self.axis_joints:
            a = self.joint_axes(theta, base_skel)
            out = with_hinge_axes(out, dict(zip(self.axis_joints, a, strict=True)))
        return out

    def trial_params(self, theta: dict) -> TrialParams:
        """Per-trial parameters in physical units (leading axis = trial)."""
        tr = theta["trial"]
        dt = _dtype_of(theta)
        if "com0" in tr:
            lead = tr["com0"].shape[:-1]
        elif "ml" in tr:
            lead = tr["ml"].shape[:-2]
        else:
            lead = ()
        z3 = jnp.zeros((*lead, 3), dt)
        ml = tr.get("ml", jnp.zeros((*lead, max(self.ncontact, 0), 0), dt))
        return TrialParams(tr.get("com0", z3), tr.get("vcom0", z3), ml)

    # ---- priors ----------------------------------------------------------------------------
    def prior_residuals(self, theta: dict, base_skel: Skeleton) -> Float[Array, " nprior"]:
        """Standardised prior residuals ``(value - prior mean) / prior sd``.

        One per free body parameter, plus one gauge residual for the softmax mass logits.
        """
        out = []
        if self.mass_bodies:
            idx = jnp.asarray(self.mass_bodies)
            m = self.masses(theta, base_skel)[idx]
            out.append((m - self.prior_mass[idx]) / self.prior_mass_sd[idx])
            if self.total_mass is not None:
                a = theta["body"]["mass"]
                out.append(jnp.mean(a)[None])
        if self.com_bodies and self.com_axes:
            idx = jnp.asarray(self.com_bodies)
            ax = jnp.asarray(self.com_axes)
            c = self.coms(theta, base_skel)[idx][:, ax]
            r = (c - self.prior_com[idx][:, ax]) / self.prior_com_sd[idx][:, ax]
            out.append(r.ravel())
        if self.inertia == "cholesky" and self.inertia_bodies:
            idx = jnp.asarray(self.inertia_bodies)
            J = self.inertias(theta, base_skel)[idx]
            J0 = self.prior_inertia[idx]
            scale = jnp.trace(J0, axis1=1, axis2=2)[:, None, None] / 3 * self.prior_inertia_sd
            iu = np.triu_indices(3)
            out.append(((J - J0) / scale)[:, iu[0], iu[1]].ravel())
        if self.joint_bodies:
            idx = jnp.asarray(self.joint_bodies)
            d = theta["body"]["joint"] * _CM
            out.append((d / self.prior_joint_sd[idx]).ravel())
        if self.axis_joints:
            out.append((theta["body"]["axis"] * _CRAD / self.prior_axis_sd).ravel())
        if self.marker_free:
            out.append((theta["body"]["marker"] * _CM / self.prior_marker_sd).ravel())
        if not out:
            return jnp.zeros((0,), _dtype_of(theta))
        return jnp.concatenate(out)

    # ---- reporting -------------------------------------------------------------------------
    def physical(self, theta: dict, base_skel: Skeleton) -> dict[str, Array]:
        """The free physical quantities as flat vectors, for reporting and uncertainty.

        Returns:
            dict of 1-D arrays: ``mass`` (free bodies, kg), ``com`` (free bodies x free axes,
            m, reference frame), ``joint`` (free joints x 3, m, parent frame), ``inertia``
            (free bodies x 6 upper-triangle entries, kg m^2), ``axis`` (free hinges x the
            two tilt tangents ``(u, v)``, rad), ``marker`` (m).
        """
        out = {}
        if self.mass_bodies:
            out["mass"] = self.masses(theta, base_skel)[jnp.asarray(self.mass_bodies)]
        if self.com_bodies and self.com_axes:
            c = self.coms(theta, base_skel)[jnp.asarray(self.com_bodies)]
            out["com"] = c[:, jnp.asarray(self.com_axes)].ravel()
        if self.joint_bodies:
            out["joint"] = (theta["body"]["joint"] * _CM).ravel()
        if self.inertia == "cholesky" and self.inertia_bodies:
            J = self.inertias(theta, base_skel)[jnp.asarray(self.inertia_bodies)]
            iu = np.triu_indices(3)
            out["inertia"] = J[:, iu[0], iu[1]].ravel()
        if self.axis_joints:
            out["axis"] = (theta["body"]["axis"] * _CRAD).ravel()
        if self.marker_free:
            out["marker"] = (theta["body"]["marker"] * _CM).ravel()
        return out

    def physical_names(self) -> dict[str, list[str]]:
        """Labels matching :meth:`physical` (e.g. ``com[r_thigh].z``)."""
        ax = "xyz"
        bn, mn = self.body_names, self.marker_names
        out = {}
        if self.mass_bodies:
            out["mass"] = [f"mass[{bn[i]}]" for i in self.mass_bodies]
        if self.com_bodies and self.com_axes:
            out["com"] = [f"com[{bn[i]}].{ax[a]}" for i in self.com_bodies for a in self.com_axes]
        if self.joint_bodies:
            out["joint"] = [f"joint[{bn[i]}].{a}" for i in self.joint_bodies for a in ax]
        if self.inertia == "cholesky" and self.inertia_bodies:
            iu = np.triu_indices(3)
            out["inertia"] = [
                f"inertia[{bn[i]}].{ax[r]}{ax[c]}"
                for i in self.inertia_bodies
                for r, c in zip(*iu, strict=True)
            ]
        if self.axis_joints:
            jn = self.joint_names
            out["axis"] = [f"axis[{jn[j]}].{a}" for j in self.axis_joints for a in "uv"]
        if self.marker_free:
            out["marker"] = [f"marker[{mn[k]}].{a}" for k in self.marker_free for a in ax]
        return out

    def prior_sd(self) -> dict[str, np.ndarray]:
        """Prior SD of each entry of :meth:`physical` (inf where there is no prior)."""
        out = {}
        if self.mass_bodies:
            out["mass"] = np.asarray(self.prior_mass_sd)[list(self.mass_bodies)]
        if self.com_bodies and self.com_axes:
            sd = np.asarray(self.prior_com_sd)[list(self.com_bodies)]
            out["com"] = sd[:, list(self.com_axes)].ravel()
        if self.joint_bodies:
            out["joint"] = np.asarray(self.prior_joint_sd)[list(self.joint_bodies)].ravel()
        if self.inertia == "cholesky" and self.inertia_bodies:
            J0 = np.asarray(self.prior_inertia)[list(self.inertia_bodies)]
            sc = np.trace(J0, axis1=1, axis2=2) / 3 * float(self.prior_inertia_sd)
            out["inertia"] = np.repeat(sc, 6)
        if self.axis_joints:
            out["axis"] = np.full(2 * len(self.axis_joints), float(self.prior_axis_sd))
        if self.marker_free:
            out["marker"] = np.full(3 * len(self.marker_free), float(self.prior_marker_sd))
        return out


def _dtype_of(theta) -> jnp.dtype:
    leaves = jax.tree_util.tree_leaves(theta)
    return leaves[0].dtype if leaves else jnp.float64


def _second_moment(J):
    """Second-moment matrix S = int r r^T dm of an inertia tensor J: S = tr(J)/2 1 - J."""
    J = jnp.asarray(J)
    return 0.5 * jnp.trace(J) * jnp.eye(3, dtype=J.dtype) - J


def _chol_params(S):
    """Log-Cholesky parameters (log L00, log L11, log L22, L10, L20, L21) of an SPD S."""
    L = jnp.linalg.cholesky(S)
    return jnp.stack(
        [jnp.log(L[0, 0]), jnp.log(L[1, 1]), jnp.log(L[2, 2]), L[1, 0], L[2, 0], L[2, 1]]
    )


def _chol_matrix(p):
    z = jnp.zeros_like(p[0])
    L = jnp.stack(
        [
            jnp.stack([jnp.exp(p[0]), z, z]),
            jnp.stack([p[3], jnp.exp(p[1]), z]),
            jnp.stack([p[4], p[5], jnp.exp(p[2])]),
        ]
    )
    return L @ L.T


def param_map(
    skel: Skeleton,
    *,
    masses: bool | Sequence = True,
    com: bool | Sequence = True,
    com_axes: str = "xyz",
    inertia: str = "scale",
    joint_centres: bool | Sequence = False,
    joint_axes: bool | Sequence = False,
    markers: bool | Sequence = False,
    ntrial: int = 0,
    ncontact: int = 0,
    nbasis: int = 0,
    trial_state: bool = True,
    total_mass: float | str | None = "fixed",
    prior: Skeleton | None = None,
    mass_sd: float = 0.2,
    com_sd: float | Sequence[float] = 0.02,
    inertia_sd: float = 0.3,
    joint_sd: float = 0.02,
    marker_sd: float = 0.01,
    com_param: str = "moment",
    axis_sd: float = 0.1,
) -> ParamMap:
    """Build a :class:`ParamMap` for ``skel``.

    Args:
        skel: the base skeleton (its numbers are the starting point).
        masses: free segment masses: True (all), False, or body names.
        com: free CoM offsets: True, False, or body names.
        com_axes: which body-frame axes of the CoM offsets are free, e.g. ``"xz"``.
        inertia: ``"fixed"``, ``"scale"`` (with mass) or ``"cholesky"`` (free, physical).
        joint_centres: free joint centres (bodies other than roots): True, False, or names.
        joint_axes: free hinge axes: True (every body jointed by one hinge only), False, or
            names of such bodies.
        markers: free marker offsets: True, False, or marker names.
        ntrial: number of trials (per-trial parameters).
        ncontact: number of contacts with an estimated medial-lateral force.
        nbasis: spline basis functions per contact and trial for that force.
        trial_state: free initial CoM position/velocity per trial.
        total_mass: ``"fixed"`` (keep ``skel``'s total mass), a number [kg], or None (free).
        prior: skeleton holding prior means (default ``skel``).
        mass_sd: prior SD of masses relative to the prior mass.
        com_sd: prior SD of CoM offsets [m] (scalar or per axis).
        inertia_sd: prior SD of inertias relative to trace/3 (``"cholesky"`` only).
        joint_sd: prior SD of joint-centre offsets [m].
        marker_sd: prior SD of marker offsets [m].
        com_param: ``"moment"`` (free first moment m c, the default) or ``"offset"`` (free CoM
            offset); see the module docstring.
        axis_sd: prior SD of the hinge-axis tilts [rad].

    Returns:
        The :class:`ParamMap`.
    """
    if prior is None:
        prior = skel
    if prior.nbody != skel.nbody:
        raise ValueError(f"`prior` has {prior.nbody} bodies, `skel` has {skel.nbody}")
    mb = _resolve(skel, masses, "masses")
    mb = tuple(i for i in mb if float(skel.mass[i]) > 0)
    cb = _resolve(skel, com, "com")
    cb = tuple(i for i in cb if float(skel.mass[i]) > 0)
    axes = tuple(sorted({"xyz".index(c) for c in com_axes}))
    ib = cb if inertia == "cholesky" else ()
    jb = _resolve(skel, joint_centres, "joint_centres", exclude_root=True)
    aj = single_hinge_joints(skel, joint_axes)
    if markers is True:
        mk = tuple(range(len(skel.marker_names)))
    elif not markers:
        mk = ()
    else:
        mk = tuple(m if isinstance(m, int) else skel.marker_index(m) for m in markers)
    if total_mass == "fixed":
        tm = jnp.asarray(skel.mass.sum())
    elif total_mass is None:
        tm = None
    else:
        tm = jnp.asarray(float(total_mass), skel.dtype)
    dt = skel.dtype
    pm = jnp.asarray(prior.mass, dt)
    com_sd_v = jnp.broadcast_to(jnp.asarray(com_sd, dt), (3,))
    return ParamMap(
        mass_bodies=mb,
        com_bodies=cb,
        com_axes=axes,
        inertia=inertia,
        inertia_bodies=ib,
        joint_bodies=jb,
        marker_free=mk,
        ntrial=int(ntrial),
        ncontact=int(ncontact),
        nbasis=int(nbasis),
        trial_state=bool(trial_state),
        body_names=skel.body_names,
        marker_names=skel.marker_names,
        total_mass=tm,
        prior_mass=pm,
        prior_mass_sd=mass_sd * pm,
        prior_com=jnp.asarray(prior.com, dt),
        prior_com_sd=jnp.broadcast_to(com_sd_v, (skel.nbody, 3)),
        prior_inertia=jnp.asarray(prior.inertia, dt),
        prior_inertia_sd=jnp.asarray(inertia_sd, dt),
        prior_joint_sd=jnp.full((skel.nbody, 3), joint_sd, dt),
        prior_marker_sd=jnp.asarray(marker_sd, dt),
        com_param=com_param,
        axis_joints=aj,
        joint_names=tuple(j.name for j in skel.joints),
        axis_basis=jnp.asarray(
            np.stack([normal_pair(np.asarray(skel.joints[j].axis, float)) for j in aj])
            if aj
            else np.zeros((0, 2, 3)),
            dt,
        ),
        prior_axis_sd=jnp.asarray(axis_sd, dt),
    )


def with_hinge_axes(skel: Skeleton, axes: dict) -> Skeleton:
    """``skel`` with the axes of hinges ``{joint index: axis}`` replaced (in its dtype)."""
    if not axes:
        return skel
    return eqx.tree_at(
        lambda s: tuple(s.joints[j].axis for j in axes),
        skel,
        tuple(jnp.asarray(v, skel.joints[j].axis.dtype) for j, v in axes.items()),
    )


def normal_pair(a) -> np.ndarray:
    """Two orthonormal vectors normal to ``a`` (2, 3)."""
    a = a / np.linalg.norm(a)
    ref = np.eye(3)[int(np.argmin(np.abs(a)))]
    e1 = np.cross(a, ref)
    e1 /= np.linalg.norm(e1)
    return np.stack([e1, np.cross(a, e1)])


def single_hinge_joints(skel: Skeleton, which) -> tuple[int, ...]:
    """Joint indices of the hinges that are their body's only joint, for ``which`` bodies."""
    if which is False or which is None:
        return ()
    by_body: dict[int, list[int]] = {}
    for j, b in enumerate(skel.joint_body):
        by_body.setdefault(b, []).append(j)
    single = {
        b: js[0] for b, js in by_body.items() if len(js) == 1 and skel.joints[js[0]].kind == "hinge"
    }
    if which is True:
        return tuple(sorted(single.values()))
    if isinstance(which, str):
        raise ValueError(f"`joint_axes` must be True, False or a list of body names, got {which!r}")
    out = []
    for name in which:
        b = skel.body_index(name)
        if b not in single:
            kinds = [skel.joints[j].kind for j in by_body.get(b, [])]
            raise ValueError(
                f"`joint_axes`: body '{name}' is not jointed by a single hinge (its joints: "
                f"{kinds or 'none'}); bodies that are: "
                f"{', '.join(skel.body_names[k] for k in sorted(single))}"
            )
        out.append(single[b])
    return tuple(sorted(out))
