"""Muscle recruitment: muscle forces that produce given joint torques (static optimisation).

The inverse problem of a musculoskeletal model: at each frame, the generalised forces ``tau``
from inverse dynamics must be produced by muscle tensions ``t`` (``R^T t = tau`` with the
moment arms ``R``), and among the infinitely many solutions the central nervous system is
assumed to pick the one that minimises a recruitment criterion (Crowninshield and Brand 1981;
the polynomial criteria of AnyBody, Damsgaard et al. 2006):

    minimise   sum_i (t_i / N_i)^p  +  sum_j (r_j / rho_j)^2
    subject to R^T t + r = tau,  0 <= t_i <= N_i,

with muscle strengths ``N_i`` (maximal isometric force) and reserve actuators ``r_j`` (one
per driven coordinate, weak by default, as in OpenSim's static optimisation) that keep every
frame feasible and show where the muscles cannot produce the torque. ``t_i / N_i`` is the
muscle activity (1 = the muscle at its strength); ``p = 2`` is the quadratic criterion, larger
``p`` spreads the load more evenly (``p -> infinity`` is AnyBody's min/max criterion).

- :class:`MuscleModel` reads the muscles of a MuJoCo model (MJCF; e.g. MyoSuite): names,
  strengths and the couplings of dependent joints (MuJoCo joint equalities, e.g. the knee's
  translations and rotations as polynomials of the knee angle), and gives moment arms from
  MuJoCo C at any pose.
- :func:`recruit` solves the problem above for a batch of frames in JAX (jitted, float32 and
  float64): a primal-dual interior-point method on the muscle activities with a fixed number
  of Newton steps, and the projected-gradient (KKT) residual to judge convergence.
  :func:`recruit_minmax` is the min/max criterion (the least largest activity).
- :class:`LineMuscles` are via-point muscles on a jaxbio Skeleton (moment arms by autodiff),
  :func:`joint_actuators` torque actuators on single coordinates, :func:`contact_actuators`
  compression-only supports; :func:`point_wrenches` and :func:`subtree_wrenches` turn their
  forces into what each joint's bones carry.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

__all__ = [
    "LineMuscles",
    "MuscleModel",
    "Recruitment",
    "contact_actuators",
    "contact_forces",
    "joint_actuators",
    "point_wrenches",
    "recruit",
    "recruit_minmax",
    "subtree_wrenches",
]


@dataclass(frozen=True)
class _Coupling:
    dependent: int  # dof index of the dependent joint
    independent: int  # dof index of the joint it follows
    coef: tuple  # polynomial a0..a4 of (x - x0)
    y0: float
    x0: float


class MuscleModel:
    """The muscles of a MuJoCo model and the coupled coordinates they act through.

    Attributes:
        model: the ``mujoco.MjModel``.
        names: muscle (actuator) names, (nu,).
        strength: maximal isometric force of each muscle [N], (nu,).
        dof_names: MuJoCo's degrees of freedom in qvel order (those of
            :func:`jaxbio.load_mjcf` as well), (nv,).
        driven: dof indices of the independent coordinates the recruitment balances: every
            hinge/slide dof that no joint equality makes dependent, and with
            ``include_root=True`` the dofs of free and ball joints as well (muscles, internal
            forces, cannot move a free root: include it when contact actuators
            (:func:`contact_actuators`) carry the body).
        couplings: dependent dof -> (independent dof, polynomial) from MuJoCo joint equalities.
    """

    def __init__(self, model, *, name: str = "model", include_root: bool = False):
        import mujoco

        m = model
        self.model = m
        self._d = mujoco.MjData(m)
        self.name = name
        mus = [
            i
            for i in range(m.nu)
            if m.actuator_gaintype[i] == mujoco.mjtGain.mjGAIN_MUSCLE
            or m.actuator_dyntype[i] == mujoco.mjtDyn.mjDYN_MUSCLE
        ]
        if not mus:
            raise ValueError(f"{name}: no muscle actuators (MuJoCo <muscle>) in the model")
        self._act = np.asarray(mus, int)
        self.names = tuple(m.actuator(i).name or f"muscle{i}" for i in mus)
        # MuJoCo stores the maximal isometric force in gainprm[2] (computed by the compiler
        # from `scale` when the file gives force = -1)
        self.strength = np.asarray([float(m.actuator_gainprm[i, 2]) for i in mus])
        if np.any(~np.isfinite(self.strength)) or np.any(self.strength <= 0):
            bad = [n for n, s in zip(self.names, self.strength, strict=True) if not s > 0]
            raise ValueError(f"{name}: muscles without a positive strength: {bad}")
        dof_names = []
        for j in range(m.njnt):
            jn = m.joint(j).name or f"joint{j}"
            n = {0: 6, 1: 3}.get(int(m.jnt_type[j]), 1)
            dof_names += [jn] if n == 1 else [f"{jn}_{k}" for k in range(n)]
        self.dof_names = tuple(dof_names)
        self.nv = m.nv
        couplings = []
        for e in range(m.neq):
            if int(m.eq_type[e]) != int(mujoco.mjtEq.mjEQ_JOINT) or not m.eq_active0[e]:
                continue
            j1, j2 = int(m.eq_obj1id[e]), int(m.eq_obj2id[e])
            if j2 < 0:  # a joint locked to a constant
                couplings.append(
                    _Coupling(int(m.jnt_dofadr[j1]), -1, (float(m.eq_data[e, 0]),), 0.0, 0.0)
                )
                continue
            couplings.append(
                _Coupling(
                    int(m.jnt_dofadr[j1]),
                    int(m.jnt_dofadr[j2]),
                    tuple(float(c) for c in m.eq_data[e, :5]),
                    float(m.qpos0[m.jnt_qposadr[j1]]),
                    float(m.qpos0[m.jnt_qposadr[j2]]),
                )
            )
        self.couplings = tuple(couplings)
        dep = {c.dependent for c in couplings}
        driven = []
        for j in range(m.njnt):
            a = int(m.jnt_dofadr[j])
            if int(m.jnt_type[j]) in (2, 3):  # slide, hinge
                if a not in dep:
                    driven.append(a)
            elif include_root:  # free or ball: all of its dofs
                driven += list(range(a, a + (6 if int(m.jnt_type[j]) == 0 else 3)))
        self.driven = tuple(sorted(driven))

    @classmethod
    def from_mjcf(cls, path_or_xml: str | Path, *, include_root: bool = False) -> MuscleModel:
        """Read the muscles of an MJCF file (or XML string) with MuJoCo's own parser."""
        import mujoco

        s = str(path_or_xml)
        if s.lstrip().startswith("<"):
            return cls(mujoco.MjModel.from_xml_string(s), name="xml", include_root=include_root)
        p = Path(s)
        if not p.is_file():
            raise FileNotFoundError(f"`path_or_xml`: no such file: {s!r}")
        return cls(mujoco.MjModel.from_xml_path(str(p)), name=p.name, include_root=include_root)

    # ---- coordinates ---------------------------------------------------------------------
    def coupled_qpos(self, qpos: np.ndarray) -> np.ndarray:
        """``qpos`` (..., nq) with every dependent joint set from the joint it follows."""
        q = np.array(qpos, float, copy=True)
        qadr = self.model.jnt_qposadr
        dof_jnt = self.model.dof_jntid
        for c in self.couplings:
            a = qadr[dof_jnt[c.dependent]]
            if c.independent < 0:
                q[..., a] = c.coef[0]
                continue
            x = q[..., qadr[dof_jnt[c.independent]]] - c.x0
            q[..., a] = c.y0 + sum(ck * x**k for k, ck in enumerate(c.coef))
        return q

    def coupling_matrix(self, qpos: np.ndarray) -> np.ndarray:
        """G (..., nv, ndriven): velocities of all dofs per unit velocity of the driven ones.

        Generalised forces of the driven coordinates are ``G^T tau``; moment arms ``R G``.
        """
        qpos = np.asarray(qpos, float)
        shape = qpos.shape[:-1]
        G = np.zeros((*shape, self.nv, len(self.driven)))
        col = {d: k for k, d in enumerate(self.driven)}
        for d, k in col.items():
            G[..., d, k] = 1.0
        qadr = self.model.jnt_qposadr
        dof_jnt = self.model.dof_jntid
        for c in self.couplings:
            if c.independent < 0 or c.independent not in col:
                continue
            x = qpos[..., qadr[dof_jnt[c.independent]]] - c.x0
            G[..., c.dependent, col[c.independent]] = sum(
                k * ck * x ** (k - 1) for k, ck in enumerate(c.coef) if k > 0
            )
        return G

    # ---- moment arms -----------------------------------------------------------------------
    def _poses(self, qpos) -> np.ndarray:
        """``qpos`` as (T, nq) float64, checked for shape and finiteness."""
        qpos = np.atleast_2d(np.asarray(qpos, float))
        if qpos.ndim != 2 or qpos.shape[1] != self.model.nq:
            raise ValueError(f"`qpos` must have shape (T, {self.model.nq}), got {qpos.shape}")
        if not np.all(np.isfinite(qpos)):
            raise ValueError("`qpos` holds NaN or inf")
        return qpos

    def moment_arms(self, qpos: np.ndarray) -> np.ndarray:
        """Moment arms R (T, nu, nv) at each pose: ``tau = R^T t`` for tensions ``t >= 0``.

        From MuJoCo C (tendon Jacobians of ``mj_fwdPosition``); MuJoCo's actuator moment has
        the opposite sign, since a muscle's actuator force is negative when it pulls.
        """
        import mujoco

        qpos = self._poses(qpos)
        m, d = self.model, self._d
        out = np.zeros((qpos.shape[0], len(self.names), m.nv))
        dense = np.zeros((m.nu, m.nv))
        for k, q in enumerate(qpos):
            d.qpos[:] = q
            mujoco.mj_fwdPosition(m, d)
            mujoco.mju_sparse2dense(
                dense, d.actuator_moment, d.moment_rownnz, d.moment_rowadr, d.moment_colind
            )
            out[k] = -dense[self._act]
        return out

    def _lengths(self, qpos, qvel):
        import mujoco

        qpos = self._poses(qpos)
        qvel = np.zeros((qpos.shape[0], self.model.nv)) if qvel is None else np.atleast_2d(qvel)
        if qvel.shape != (qpos.shape[0], self.model.nv):
            raise ValueError(
                f"`qvel` must have shape ({qpos.shape[0]}, {self.model.nv}), got {qvel.shape}"
            )
        m, d = self.model, self._d
        L = np.zeros((qpos.shape[0], len(self.names)))
        V = np.zeros_like(L)
        for k in range(qpos.shape[0]):
            d.qpos[:], d.qvel[:] = qpos[k], qvel[k]
            mujoco.mj_fwdPosition(m, d)
            mujoco.mj_fwdVelocity(m, d)
            L[k], V[k] = d.actuator_length[self._act], d.actuator_velocity[self._act]
        return L, V

    def strength_at(self, qpos: np.ndarray, qvel: np.ndarray | None = None) -> np.ndarray:
        """Active force capacity F0 FL(l) FV(v) of each muscle at each pose [N], (T, nu).

        MuJoCo's muscle model (``mju_muscleGain``: force-length and force-velocity curves of
        the normalised fibre length and velocity) at full activation; velocities default to
        zero (isometric). Use it as ``strength`` in :func:`recruit` instead of the isometric
        maximum :attr:`strength`.
        """
        import mujoco

        L, V = self._lengths(qpos, qvel)
        return self._per_muscle(
            L,
            lambda k, j, lr, a0, i: (
                -mujoco.mju_muscleGain(
                    L[k, j], V[k, j], lr, a0, self.model.actuator_gainprm[i, :9].astype(float)
                )
            ),
        )

    def passive_force(self, qpos: np.ndarray) -> np.ndarray:
        """Passive (parallel elastic) tension of each muscle at each pose [N], (T, nu).

        MuJoCo's ``mju_muscleBias``. Passive tensions act whatever the activation: subtract
        their torques, ``R^T f_p``, from ``tau`` before recruiting.
        """
        import mujoco

        L, _ = self._lengths(qpos, None)
        return self._per_muscle(
            L,
            lambda k, j, lr, a0, i: (
                -mujoco.mju_muscleBias(
                    L[k, j], lr, a0, self.model.actuator_biasprm[i, :9].astype(float)
                )
            ),
        )

    def _per_muscle(self, L, fn):
        """(T, nu) array of ``fn(frame, muscle, lengthrange, acc0, actuator index)``."""
        out = np.zeros_like(L)
        for j, i in enumerate(self._act):
            lr = np.asarray(self.model.actuator_lengthrange[i], float)
            a0 = float(self.model.actuator_acc0[i])
            for k in range(L.shape[0]):
                out[k, j] = fn(k, j, lr, a0, i)
        return out

    def driven_problem(self, qpos: np.ndarray, tau: np.ndarray, extra=None):
        """Moment arms and torques of the driven coordinates: (R G (T, n, nd), G^T tau (T, nd)).

        Args:
            qpos: poses (T, nq); dependent joints must already follow their couplings.
            tau: generalised forces (T, nv) from inverse dynamics in MuJoCo's qvel order.
            extra: moment arms (T, ne, nv) of further actuators (e.g.
                :func:`contact_actuators`), appended after the muscles (n = nu + ne).
        """
        qpos = np.atleast_2d(np.asarray(qpos, float))
        tau = np.atleast_2d(np.asarray(tau, float))
        if tau.shape != (qpos.shape[0], self.nv):
            raise ValueError(
                f"`tau` must have shape ({qpos.shape[0]}, {self.nv}) to match `qpos`, "
                f"got {tau.shape}"
            )
        G = self.coupling_matrix(qpos)
        R = self.moment_arms(qpos)
        if extra is not None:
            extra = np.asarray(extra, float)
            if extra.ndim != 3 or extra.shape[0] != R.shape[0] or extra.shape[2] != self.nv:
                raise ValueError(
                    f"`extra` must have shape ({R.shape[0]}, ne, {self.nv}), got {extra.shape}"
                )
            R = np.concatenate([R, extra], axis=1)
        return np.einsum("tmv,tvd->tmd", R, G), np.einsum("tvd,tv->td", G, tau)

    @property
    def driven_names(self) -> tuple[str, ...]:
        """Names of the driven coordinates (the columns of the driven problem)."""
        return tuple(self.dof_names[d] for d in self.driven)


def contact_actuators(skel, q, points, *, mu: float = 0.8, normal=(0.0, 0.0, 1.0)):
    """Moment arms of unilateral contact actuators: support points that can only push.

    Each point (a body and a point in its frame) gets four actuators along the edges of a
    friction pyramid around ``normal``, ``(n + mu t) / |n + mu t|`` for the two tangent axes
    and both signs: non-negative edge forces give any contact force inside the pyramid (the
    "support points" of AnyBody-style models, recruited together with the muscles). The
    generalised force of an edge force ``f`` is ``J_p^T d f``: the rows returned. With
    ``mu = 0`` the four edges coincide with the normal (a frictionless support).

    Args:
        skel: the jaxbio Skeleton of the same model (:func:`jaxbio.load_mjcf`).
        q: poses (T, nq) in the Skeleton's (MuJoCo's) qpos layout.
        points: sequence of (body name or index, point (3,) in the body frame [m]).
        mu: friction coefficient of the pyramid.
        normal: world direction the contacts push along, (3,) or one per frame (T, 3) (a
            support that moves, such as a rocking seat).

    Returns:
        (moment arms (T, 4 len(points), nv), names (4 len(points),)).
    """
    from .kinematics import body_jacobian

    q = jnp.atleast_2d(jnp.asarray(q))
    if q.shape[-1] != skel.nq:
        raise ValueError(f"`q` must have shape (T, {skel.nq}), got {q.shape}")
    if not mu >= 0:
        raise ValueError(f"`mu` must be >= 0, got {mu}")
    n = np.asarray(normal, float)
    if n.shape not in ((3,), (q.shape[0], 3)) or not np.all(np.linalg.norm(n, axis=-1) > 0):
        raise ValueError(
            f"`normal` must be a non-zero (3,) vector or one per frame ({q.shape[0]}, 3), "
            f"got shape {n.shape}"
        )
    n = jnp.asarray(np.broadcast_to(n, (q.shape[0], 3)), q.dtype)
    bodies, pts, names = _contact_points(skel, points, q.dtype)

    def frame(qq, nn):  # (npoint * 4, nv): the edges of every point at one pose
        D = _pyramid(nn, mu)
        Jv = jnp.stack([body_jacobian(skel, qq, b, p)[1] for b, p in zip(bodies, pts, strict=True)])
        return jnp.einsum("ej,pjv->pev", D, Jv).reshape(-1, skel.nv)

    return np.asarray(jax.jit(jax.vmap(frame))(q, n)), tuple(names)


def _contact_points(skel, points, dtype):
    bodies, pts, names = [], [], []
    for body, point in points:
        b = int(body if isinstance(body, int | np.integer) else skel.body_index(body))
        bodies.append(b)
        pts.append(jnp.asarray(point, dtype))
        name = skel.body_names[b]
        names += [f"{name}{list(np.round(np.asarray(point), 4))}.edge{k}" for k in range(4)]
    return bodies, pts, names


def contact_forces(skel, q, points, edge_force, *, mu: float = 0.8, normal=(0.0, 0.0, 1.0)):
    """World contact forces and points from the edge forces of :func:`contact_actuators`.

    Args:
        skel: the Skeleton.
        q: one pose (nq,).
        points: as for :func:`contact_actuators`.
        edge_force: non-negative edge forces (4 len(points),) [N].
        mu: friction coefficient of the pyramid.
        normal: world direction of the support at this frame (3,).

    Returns:
        (force at each point (npoint, 3) [N], world position of each point (npoint, 3) [m],
        body index of each point).
    """
    from .kinematics import forward_kinematics

    bodies, pts, _ = _contact_points(skel, points, jnp.result_type(q))
    D = _pyramid(jnp.asarray(normal, jnp.result_type(q)), mu)
    f = jnp.einsum("pe,ej->pj", jnp.reshape(edge_force, (len(bodies), 4)), D)
    kin = forward_kinematics(skel, q)
    b = np.asarray(bodies)
    x = kin.position[b] + jnp.einsum("pij,pj->pi", kin.rotation[b], jnp.stack(pts))
    return f, x, tuple(bodies)


class Recruitment(eqx.Module):
    """Result of :func:`recruit` (arrays with the batch shape of the inputs in front).

    Attributes:
        force: muscle tensions [N], (..., nu).
        activity: tension / strength, (..., nu).
        reserve: reserve actuator torques/forces [N m or N], (..., nd): what the muscles
            leave of ``tau`` (``R^T t + reserve = tau``).
        kkt: projected-gradient norm of the criterion, relative to its gradient at zero
            tension (below ~1e-6: converged), (...,).
        objective: criterion value at the solution, (...,).
    """

    force: Array
    activity: Array
    reserve: Array
    kkt: Array
    objective: Array


def recruit(
    R: Float[Array, "... nu nd"],
    tau: Float[Array, "... nd"],
    strength: Float[Array, "... nu"],
    *,
    power: float = 3.0,
    reserve: float | Float[Array, " nd"] = 1.0,
    iterations: int = 40,
) -> Recruitment:
    """Muscle tensions that produce ``tau`` with the least recruitment criterion.

    Solves ``min sum (t/N)^p + sum (r/rho)^2  s.t.  R^T t + r = tau, 0 <= t <= N`` frame by
    frame (leading batch dimensions are vmapped).

    Args:
        R: moment arms of the muscles about the driven coordinates [m or 1], (..., nu, nd)
            (:meth:`MuscleModel.driven_problem`).
        tau: generalised forces of the driven coordinates [N m or N], (..., nd).
        strength: muscle strengths N [N], (..., nu) or (nu,).
        power: exponent p of the criterion, >= 2 (3, the default, is the polynomial criterion
            of paper 002 and AnyBody; 2 that of OpenSim's static optimisation).
        reserve: reserve actuator strength rho [N m] per driven coordinate (scalar or (nd,)).
            Small values make reserves expensive: they then carry only what the muscles
            cannot.
        iterations: interior-point iterations (fixed, so that the solver jits; 30 reach
            round-off on the MyoSuite leg's 80 muscles in float64).

    Returns:
        :class:`Recruitment`.
    """
    if not power >= 2.0:
        raise ValueError(
            f"`power` must be >= 2 (a convex, twice differentiable criterion), got {power}"
        )
    R, tau, N, rho, batch = _recruit_inputs(R, tau, strength, reserve)
    out = _recruit_batch(R, tau, N, rho, float(power), int(iterations))
    return jax.tree_util.tree_map(lambda x: x.reshape(*batch, *x.shape[1:]), out)


def _recruit_inputs(R, tau, strength, reserve):
    """Checked, broadcast and flattened inputs of the recruitment solvers, and the batch shape."""
    R = jnp.asarray(R)
    tau = jnp.asarray(tau, R.dtype)
    N = jnp.asarray(strength, R.dtype)
    if R.ndim < 2:
        raise ValueError(f"`R` must have shape (..., nu, nd), got {R.shape}")
    nu, nd = R.shape[-2:]
    if tau.shape[-1] != nd:
        raise ValueError(f"`tau` must end in nd = {nd} (from `R`), got shape {tau.shape}")
    if N.shape[-1] != nu:
        raise ValueError(f"`strength` must end in nu = {nu} (from `R`), got shape {N.shape}")
    # checks on concrete inputs (numpy, so that nothing is staged under an outer jit)
    concrete = lambda x: not isinstance(x, jax.core.Tracer)  # noqa: E731
    for name, x in (("R", R), ("tau", tau), ("strength", N)):
        if concrete(x) and not np.all(np.isfinite(np.asarray(x))):
            raise ValueError(f"`{name}` holds NaN or inf")
    if concrete(N) and not np.all(np.asarray(N) > 0):
        raise ValueError("`strength` must be positive for every actuator")
    if concrete(reserve) and not np.all(np.asarray(reserve) > 0):
        raise ValueError(f"`reserve` must be positive, got {reserve!r}")
    rho = jnp.broadcast_to(jnp.asarray(reserve, R.dtype), (nd,))
    batch = jnp.broadcast_shapes(R.shape[:-2], tau.shape[:-1], N.shape[:-1])
    R = jnp.broadcast_to(R, (*batch, nu, nd)).reshape(-1, nu, nd)
    tau = jnp.broadcast_to(tau, (*batch, nd)).reshape(-1, nd)
    N = jnp.broadcast_to(N, (*batch, nu)).reshape(-1, nu)
    return R, tau, N, rho, batch


@partial(jax.jit, static_argnums=(4, 5))
def _recruit_batch(R, tau, N, rho, p, iterations):
    one = lambda x: _recruit_one(*x, rho, p, iterations)  # noqa: E731
    if jax.default_backend() == "cpu":
        # frame by frame: XLA's CPU runtime was seen to deadlock (intermittently, idle) on a
        # vmapped form with batched Cholesky factorisations inside the loop (jax 0.10); as fast
        # as the vmapped form here
        return jax.lax.map(one, (R, tau, N))
    return jax.vmap(one)((R, tau, N))


def recruit_minmax(
    R: Float[Array, "... nu nd"],
    tau: Float[Array, "... nd"],
    strength: Float[Array, "... nu"],
    *,
    reserve: float | Float[Array, " nd"] = 1e-4,
    bisections: int = 40,
    iterations: int = 40,
    tol: float = 1e-8,
) -> Recruitment:
    """The min/max criterion: the least possible largest activity ``max_i t_i / N_i``.

    The limit ``p -> infinity`` of the polynomial criterion (paper 002: the minimum fatigue
    problem; AnyBody's min/max recruitment). The optimal bound ``beta`` is found by bisection:
    ``beta`` is feasible when the tensions ``0 <= t_i <= beta N_i`` can produce ``tau``, which
    the quadratic criterion with tensions so bounded and very weak reserves tells (its
    reserves stay at round-off exactly then). As the min/max solution is not unique, the
    tensions returned are the quadratic criterion's under the optimal bound (AnyBody adds a
    quadratic term for the same reason). Where even ``beta = 1`` is infeasible, ``beta = 1``
    and the reserves carry the rest. Actuators of very large strength (supports) are in
    effect unbounded.

    Args:
        R: moment arms (..., nu, nd).
        tau: generalised forces (..., nd).
        strength: strengths N (..., nu) or (nu,).
        reserve: reserve strength rho (small: reserves are the infeasibility test).
        bisections: halvings of [0, 1] (40: beta to ~1e-12).
        iterations: interior-point iterations of each quadratic solve.
        tol: largest reserve, relative to ``max |tau|``, that still counts as feasible (with
            the defaults, beta agrees with a linear-programming solution to ~1e-8 relative in
            float64; float32 resolves only a coarse test: ``reserve=0.1, tol=1e-3`` gave
            beta within 0.3 %; so do float64 problems with actuators of very different
            strengths, such as supports of 1e4 N: ``reserve=1e-2, tol=1e-4``).

    Returns:
        :class:`Recruitment` with ``objective`` = beta, the optimal largest activity.
    """
    R, tau, N, rho, batch = _recruit_inputs(R, tau, strength, reserve)
    out = _minmax_batch(R, tau, N, rho, int(bisections), int(iterations), float(tol))
    return jax.tree_util.tree_map(lambda x: x.reshape(*batch, *x.shape[1:]), out)


@partial(jax.jit, static_argnums=(4, 5, 6))
def _minmax_batch(R, tau, N, rho, bisections, iterations, tol):
    def one(x):
        R, tau, N = x
        scale = tol * jnp.max(jnp.abs(tau)) + jnp.finfo(R.dtype).tiny

        def solve(beta):
            return _recruit_one(R, tau, N * beta, rho, 2.0, iterations)

        def feasible(beta):
            return jnp.max(jnp.abs(solve(beta).reserve)) <= scale

        def halve(_, c):
            lo, hi = c
            mid = 0.5 * (lo + hi)
            ok = feasible(mid)
            return jnp.where(ok, lo, mid), jnp.where(ok, mid, hi)

        one_ = jnp.ones((), R.dtype)
        lo, hi = jax.lax.fori_loop(0, bisections, halve, (0.0 * one_, one_))
        r = solve(hi)
        return Recruitment(
            force=r.force, activity=r.force / N, reserve=r.reserve, kkt=r.kkt, objective=hi
        )

    if jax.default_backend() == "cpu":
        return jax.lax.map(one, (R, tau, N))
    return jax.vmap(one)((R, tau, N))


def _recruit_one(R, tau, N, rho, p, iterations):
    """One frame, by a primal-dual interior-point method on the activities a = t / N in [0, 1].

    Barrier multipliers ``zl`` (a >= 0) and ``zu`` (a <= 1); each iteration is one Newton step
    on the perturbed KKT conditions (centring sigma = 0.1, fraction to the boundary 0.99). The
    problem is convex, so the iteration needs no active-set guesses and a fixed number of
    steps reaches the optimum to round-off on well-posed frames.
    """
    A = R * N[:, None]  # torque per unit activity, (nu, nd)
    w = 1.0 / rho**2
    n = A.shape[0]
    dt = A.dtype

    def f(a):
        r = tau - A.T @ a
        return jnp.sum(jnp.abs(a) ** p) + jnp.sum(w * r * r)

    def grad(a):
        r = tau - A.T @ a
        return p * jnp.abs(a) ** (p - 1) - 2.0 * A @ (w * r)

    U = A * jnp.sqrt(2.0 * w)  # the reserves' Hessian 2 A W A^T = U U^T

    def step_to_boundary(x, dx):
        # largest s in (0, 1] with x + s dx >= 0 (times 0.99)
        ratio = jnp.where(dx < 0, -x / jnp.where(dx < 0, dx, -1.0), jnp.inf)
        return jnp.minimum(1.0, 0.99 * jnp.min(ratio))

    def body(carry, _):
        a, zl, zu = carry
        u = 1.0 - a
        mu = (a @ zl + u @ zu) / (2 * n)
        smu = 0.1 * mu
        g = grad(a)
        # Newton matrix D + U U^T: diagonal (criterion and barriers) plus the rank-nd reserve
        # term, solved by the Woodbury identity with one nd x nd Cholesky factorisation
        D = p * (p - 1) * jnp.abs(a) ** (p - 2) + zl / a + zu / u
        rhs = -g + smu / a - smu / u
        Ui = U / D[:, None]
        S = jnp.eye(U.shape[1], dtype=dt) + U.T @ Ui
        Lc = jnp.linalg.cholesky(S)
        y = jax.scipy.linalg.solve_triangular(Lc, Ui.T @ rhs, lower=True)
        y = jax.scipy.linalg.solve_triangular(Lc.T, y, lower=False)
        da = rhs / D - Ui @ y
        dzl = (smu - a * zl - zl * da) / a
        dzu = (smu - u * zu + zu * da) / u
        s_p = jnp.minimum(step_to_boundary(a, da), step_to_boundary(u, -da))
        s_d = jnp.minimum(step_to_boundary(zl, dzl), step_to_boundary(zu, dzu))
        new = (a + s_p * da, zl + s_d * dzl, zu + s_d * dzu)
        # converged to round-off (or a step that is not finite): keep the iterate
        ok = (mu > jnp.finfo(dt).eps) & jnp.all(jnp.isfinite(jnp.concatenate(new)))
        return jax.tree_util.tree_map(lambda x, y: jnp.where(ok, x, y), new, carry), None

    init = (jnp.full((n,), 0.5, dt), jnp.ones((n,), dt), jnp.ones((n,), dt))
    (a, zl, zu), _ = jax.lax.scan(body, init, None, length=iterations)
    g = grad(a)
    g0 = jnp.maximum(jnp.linalg.norm(grad(jnp.zeros_like(a))), jnp.finfo(dt).tiny)
    pg = a - jnp.clip(a - g, 0.0, 1.0)  # projected gradient (zero at the optimum)
    return Recruitment(
        force=a * N,
        activity=a,
        reserve=tau - A.T @ a,
        kkt=jnp.linalg.norm(pg) / g0,
        objective=f(a),
    )


# ---------------------------------------------------------------------------------------------
# Line muscles on a jaxbio Skeleton, joint actuators and the forces that bones carry
# ---------------------------------------------------------------------------------------------


def _pyramid(normal, mu: float):
    """Unit edges (4, 3) of the friction pyramid around ``normal`` (3,) (traceable)."""
    n = normal / jnp.linalg.norm(normal)
    ref = jnp.where(
        jnp.abs(n[0]) < 0.9, jnp.array([1.0, 0.0, 0.0], n.dtype), jnp.eye(3, dtype=n.dtype)[1]
    )
    t1 = jnp.cross(n, ref)
    t1 = t1 / jnp.linalg.norm(t1)
    t2 = jnp.cross(n, t1)
    e = jnp.stack([n + mu * s * t for t in (t1, t2) for s in (1.0, -1.0)])
    return e / jnp.linalg.norm(e, axis=1, keepdims=True)


class LineMuscles(eqx.Module):
    """Muscles as straight lines through via points fixed on the bodies of a Skeleton.

    The musculotendon path of muscle ``m`` runs through its points in order, each a point
    fixed in a body frame (origin, via points, insertion); its length is the sum of the
    straight pieces. Moment arms are ``R = -dL/dq`` (the generalised force of tension ``t`` is
    ``R^T t``), computed exactly by differentiating the lengthening velocity through
    :func:`jaxbio.kinematics.forward_kinematics`, so they hold for free and ball joints too.
    This is the via-point muscle of AnyBody and OpenSim without wrapping surfaces.

    Attributes:
        names: muscle names.
        strength: strengths N [N], (nm,).
        point_body: body index of every path point (all muscles, in order).
        point_pos: path points in their body frames [m], (npoint, 3).
        muscle_of_point: muscle index of every path point.
    """

    names: tuple[str, ...] = eqx.field(static=True)
    strength: Float[Array, " nm"]
    point_body: tuple[int, ...] = eqx.field(static=True)
    point_pos: Float[Array, "npoint 3"]
    muscle_of_point: tuple[int, ...] = eqx.field(static=True)

    @classmethod
    def from_paths(cls, skel, paths) -> LineMuscles:
        """Build from ``{name: (strength, [(body, (x, y, z)), ...])}`` (two points or more).

        Raises:
            ValueError: a path with fewer than two points, an unknown body, a non-positive
                strength, two consecutive points that coincide on one body.
        """
        names, strength, bodies, pos, owner = [], [], [], [], []
        for m, (name, (N, path)) in enumerate(paths.items()):
            if not (np.isfinite(N) and N > 0):
                raise ValueError(f"muscle {name!r}: strength must be > 0 [N], got {N!r}")
            if len(path) < 2:
                raise ValueError(
                    f"muscle {name!r}: a path needs two points or more, got {len(path)}"
                )
            prev = None
            for body, point in path:
                if isinstance(body, int | np.integer):
                    b = int(body)
                    if not 0 <= b < skel.nbody:
                        raise ValueError(f"muscle {name!r}: body index {b} out of range")
                else:
                    if body not in skel.body_names:
                        raise ValueError(
                            f"muscle {name!r}: unknown body {body!r}; "
                            f"bodies: {', '.join(skel.body_names)}"
                        )
                    b = skel.body_index(body)
                p = np.asarray(point, float).reshape(3)
                if prev is not None and prev[0] == b and np.allclose(prev[1], p):
                    raise ValueError(
                        f"muscle {name!r}: two consecutive points coincide on {body!r}"
                    )
                prev = (b, p)
                bodies.append(b)
                pos.append(p)
                owner.append(m)
            names.append(str(name))
            strength.append(float(N))
        return cls(
            tuple(names),
            jnp.asarray(strength),
            tuple(bodies),
            jnp.asarray(np.stack(pos)),
            tuple(owner),
        )

    @property
    def n(self) -> int:
        """Number of muscles."""
        return len(self.names)

    def _links(self):
        own = np.asarray(self.muscle_of_point)
        i = np.nonzero(own[:-1] == own[1:])[0]
        return i, i + 1, own[i]

    def points(self, skel, q, qd=None, *, kin=None):
        """World positions (npoint, 3) of the path points (and velocities when ``qd``)."""
        from .kinematics import forward_kinematics

        kin = forward_kinematics(skel, q, qd) if kin is None else kin
        b = np.asarray(self.point_body)
        rel = jnp.einsum("pij,pj->pi", kin.rotation[b], self.point_pos.astype(kin.position.dtype))
        x = kin.position[b] + rel
        if qd is None:
            return x
        return x, kin.linear_velocity[b] + jnp.cross(kin.angular_velocity[b], rel)

    def lengths(self, skel, q) -> Float[Array, " nm"]:
        """Path lengths [m] at one pose."""
        i, j, m = self._links()
        x = self.points(skel, q)
        seg = jnp.linalg.norm(x[j] - x[i], axis=1)
        return jax.ops.segment_sum(seg, jnp.asarray(m), num_segments=self.n)

    def moment_arms(self, skel, q) -> Float[Array, "nm nv"]:
        """``R = -dL/dq`` at one pose, (nm, nv) in the qvel layout."""
        i, j, m = self._links()

        def lengthening(qd):
            x, v = self.points(skel, q, qd)
            d = x[j] - x[i]
            u = d / jnp.linalg.norm(d, axis=1, keepdims=True)
            return jax.ops.segment_sum(
                jnp.sum(u * (v[j] - v[i]), axis=1), jnp.asarray(m), num_segments=self.n
            )

        zeros = jnp.zeros(skel.nv, jnp.result_type(q, self.point_pos))
        return -jax.jacfwd(lengthening)(zeros)

    def body_wrenches(self, skel, q, tension):
        """Forces and moments the muscles apply to every body, world frame.

        Returns:
            (force (nbody, 3) [N], moment about each body origin (nbody, 3) [N m]); each
            straight piece pulls its two end points towards each other with the tension.
        """
        from .kinematics import forward_kinematics

        i, j, m = self._links()
        kin = forward_kinematics(skel, q)
        x = self.points(skel, q, kin=kin)
        d = x[j] - x[i]
        u = d / jnp.linalg.norm(d, axis=1, keepdims=True)
        f = tension[m][:, None] * u  # on point i (towards j); -f on point j
        pf = jnp.zeros_like(x).at[i].add(f).at[j].add(-f)
        return point_wrenches(skel, q, self.point_body, x, pf, kin=kin)


def point_wrenches(skel, q, bodies, x, f, *, kin=None):
    """Sum point forces into per-body forces and moments about the body origins.

    Args:
        skel: the Skeleton.
        q: pose (nq,).
        bodies: body index of every point (static sequence of ints).
        x: world points (npoint, 3) [m].
        f: world forces at those points (npoint, 3) [N].
        kin: forward kinematics of ``q`` when already computed.

    Returns:
        (force (nbody, 3), moment about each body origin (nbody, 3)).
    """
    from .kinematics import forward_kinematics

    kin = forward_kinematics(skel, q) if kin is None else kin
    b = jnp.asarray(np.asarray(bodies, int))
    F = jax.ops.segment_sum(f, b, num_segments=skel.nbody)
    M = jax.ops.segment_sum(jnp.cross(x - kin.position[b], f), b, num_segments=skel.nbody)
    return F, M


def subtree_wrenches(skel, q, force, moment, *, kin=None):
    """Per-body wrenches summed over each body's subtree (moments about its root's origin).

    Args:
        skel: the Skeleton.
        q: pose (nq,).
        force: per-body forces (nbody, 3).
        moment: per-body moments about the body origins (nbody, 3).
        kin: forward kinematics of ``q`` when already computed.

    Returns:
        (force (nbody, 3), moment (nbody, 3)): what acts on body ``i`` and all its descendants.
    """
    from .kinematics import forward_kinematics

    kin = forward_kinematics(skel, q) if kin is None else kin
    p = kin.position
    F, M = list(force), list(moment)
    for i in reversed(range(skel.nbody)):
        k = skel.parent[i]
        if k >= 0:
            F[k] = F[k] + F[i]
            M[k] = M[k] + M[i] + jnp.cross(p[i] - p[k], F[i])
    return jnp.stack(F), jnp.stack(M)


def joint_actuators(skel, strengths) -> tuple[np.ndarray, np.ndarray, tuple[str, ...]]:
    """Torque actuators on single coordinates, a pair (+/-) per coordinate.

    The "joint muscles" of AnyBody models (OpenSim's CoordinateActuators constrained to pull
    one way each): a coordinate without muscles of its own gets two actuators of strength
    ``N`` that produce ``+tau`` and ``-tau``, recruited with the muscles by the same criterion.

    Args:
        skel: the Skeleton.
        strengths: ``{dof name: strength [N m or N]}``.

    Returns:
        (moment arms (2 n, nv), strengths (2 n,), names (2 n,)).

    Raises:
        ValueError: an unknown dof name or a non-positive strength.
    """
    rows, N, names = [], [], []
    for dof, s in strengths.items():
        if dof not in skel.dof_names:
            raise ValueError(
                f"`strengths`: unknown coordinate {dof!r}; coordinates: {', '.join(skel.dof_names)}"
            )
        if not (np.isfinite(s) and s > 0):
            raise ValueError(f"`strengths`: {dof!r} must be > 0, got {s!r}")
        k = skel.dof_names.index(dof)
        for sign, tag in ((1.0, "+"), (-1.0, "-")):
            r = np.zeros(skel.nv)
            r[k] = sign
            rows.append(r)
            N.append(float(s))
            names.append(f"{dof}{tag}")
    return np.asarray(rows).reshape(-1, skel.nv), np.asarray(N), tuple(names)
