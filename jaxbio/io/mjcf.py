"""MJCF import through MuJoCo's own compiler: the one conversion boundary to MuJoCo models.

``load_mjcf`` compiles the file with ``mujoco.MjModel`` (so defaults, ``<include>``, frames,
``inertiafromgeom`` and every MJCF rule are MuJoCo's) and converts the compiled model's
kinematic tree, joints, inertias and sites into a :class:`jaxbio.Skeleton` whose ``q``/``qd``
follow MuJoCo's qpos/qvel layout exactly. What the Skeleton has no place for (tendons,
actuators/muscles, equality constraints, joint springs/damping/armature, fluid forces, sites
on the world body) is listed in a warning and in :func:`import_report`, never dropped
silently; elements that would change
the rigid-body dynamics but cannot be represented raise ``NotImplementedError``.
"""

import os
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from ..joints import Ball, Free, Hinge, Slide
from ..skeleton import Skeleton


@dataclass
class MjcfReport:
    """What an MJCF import kept and what it did not."""

    model_name: str
    not_imported: dict[str, list[str]] = field(default_factory=dict)

    def summary(self) -> str:
        """One line per skipped category."""
        if not self.not_imported:
            return f"{self.model_name}: everything imported"
        parts = []
        for k, names in self.not_imported.items():
            shown = ", ".join(names[:5]) + (", ..." if len(names) > 5 else "")
            parts.append(f"{len(names)} {k} ({shown})")
        return f"{self.model_name}: not imported: " + "; ".join(parts)


def _compile(path_or_xml):
    import mujoco

    if isinstance(path_or_xml, mujoco.MjModel):
        return path_or_xml
    if not isinstance(path_or_xml, str | os.PathLike):
        raise TypeError(
            f"`path_or_xml` must be a file path, an MJCF string or a mujoco.MjModel, "
            f"got {type(path_or_xml).__name__}"
        )
    text = str(path_or_xml)
    if text.lstrip().startswith("<"):
        return mujoco.MjModel.from_xml_string(text)
    if not os.path.exists(text):
        raise FileNotFoundError(f"`path_or_xml`: no such MJCF file: {text}")
    return mujoco.MjModel.from_xml_path(text)


def _names(m, objtype, n):
    """Names of MuJoCo objects; unnamed ones get ``<kind><index>``, made unique if taken."""
    import mujoco

    given = [mujoco.mj_id2name(m, objtype, i) for i in range(n)]
    taken = {g for g in given if g}
    out = []
    for i, g in enumerate(given):
        if not g:
            g = base = f"{objtype.name[6:].lower()}{i}"
            k = 1
            while g in taken:
                g, k = f"{base}_{k}", k + 1
            taken.add(g)
        out.append(g)
    return out


def import_report(m) -> MjcfReport:
    """List the parts of a compiled MuJoCo model that a Skeleton does not carry."""
    import mujoco

    T = mujoco.mjtObj
    name = bytes(m.names[: m.names.find(b"\0")]).decode() if m.names else ""
    rep = MjcfReport(model_name=name or "model")
    skipped = rep.not_imported
    if m.ntendon:
        tn = _names(m, T.mjOBJ_TENDON, m.ntendon)
        skipped["tendons"] = tn
        arm = np.nonzero(np.asarray(getattr(m, "tendon_armature", np.zeros(m.ntendon))) != 0)[0]
        if arm.size:
            skipped["tendon armature (inertia MuJoCo adds along the tendon)"] = [tn[i] for i in arm]
    if m.nu:
        skipped["actuators"] = _names(m, T.mjOBJ_ACTUATOR, m.nu)
    if m.neq:
        skipped["equality constraints"] = _names(m, T.mjOBJ_EQUALITY, m.neq)
    jn = _names(m, T.mjOBJ_JOINT, m.njnt)
    for key, arr, per in (
        ("joint stiffness (springs)", m.jnt_stiffness, "jnt"),
        ("dof damping", m.dof_damping, "dof"),
        ("dof armature", m.dof_armature, "dof"),
        ("dof friction loss", m.dof_frictionloss, "dof"),
    ):
        idx = np.nonzero(np.asarray(arr) != 0)[0]
        if idx.size:
            skipped[key] = [jn[i] if per == "jnt" else jn[m.dof_jntid[i]] for i in idx]
    lim = np.nonzero(np.asarray(m.jnt_limited))[0]
    if lim.size:
        skipped["joint limits (kept by MuJoCo only)"] = [jn[i] for i in lim]
    fluid = [
        f"{k}={getattr(m.opt, k)}"
        for k in ("density", "viscosity")
        if float(getattr(m.opt, k)) != 0.0
    ]
    if np.any(np.asarray(m.opt.wind) != 0):
        fluid.append(f"wind={list(np.asarray(m.opt.wind))}")
    world_sites = [
        n for n, b in zip(_names(m, T.mjOBJ_SITE, m.nsite), m.site_bodyid, strict=True) if b == 0
    ]
    if world_sites:
        skipped["sites on the world body (not markers of the skeleton)"] = world_sites
    if fluid:
        skipped["fluid forces (option density/viscosity/wind)"] = fluid
    bn = _names(m, T.mjOBJ_BODY, m.nbody)
    mocap = np.nonzero(np.asarray(m.body_mocapid) >= 0)[0]
    if mocap.size:
        skipped["mocap motion (mocap bodies imported fixed at their model pose)"] = [
            bn[i] for i in mocap
        ]
    if np.any(np.asarray(m.body_gravcomp) != 0):
        skipped["gravity compensation"] = [bn[i] for i in np.nonzero(m.body_gravcomp)[0]]
    return rep


def _refuse_unsupported(m):
    if getattr(m, "nflex", 0):
        raise NotImplementedError("MJCF element <flex> (deformable bodies) is not supported")
    if m.nbody < 2:
        raise ValueError(
            "`path_or_xml`: the MJCF model has no body besides the world body (only static "
            "geometry), so there is no skeleton to import"
        )


def _gravity(m) -> np.ndarray:
    """Gravity as MuJoCo applies it: zero when ``<flag gravity="disable"/>`` is set."""
    import mujoco

    if int(m.opt.disableflags) & int(mujoco.mjtDisableBit.mjDSBL_GRAVITY):
        return np.zeros(3)
    return np.array(m.opt.gravity, dtype=np.float64)


def load_mjcf(path_or_xml, *, warn: bool = True) -> Skeleton:
    """Load an MJCF model (file path, XML string or ``mujoco.MjModel``) as a Skeleton.

    Bodies keep MuJoCo's order (the world body is dropped), joints and their ``qpos0``
    references are imported, inertias are rotated from MuJoCo's principal frame into the body
    frame, and sites become markers. Arrays are float64 numpy-backed; cast with
    ``skel.astype(jnp.float32)`` for float32 work.

    Mocap bodies (``mocap="true"``, e.g. the targets of reaching tasks) are imported as bodies
    welded to the world at their model pose, which is where MuJoCo keeps them until
    ``data.mocap_pos``/``mocap_quat`` move them; the report lists them.

    Args:
        path_or_xml: path to an ``.xml`` file, an MJCF string, or a compiled ``MjModel``.
        warn: emit a ``UserWarning`` listing what was not imported.

    Returns:
        The :class:`jaxbio.Skeleton`.

    Raises:
        FileNotFoundError: the path does not exist.
        NotImplementedError: the model uses an element that would change the rigid-body
            dynamics and that jaxbio cannot represent (flex).
        ValueError: the model has no body besides the world.
    """
    import mujoco

    m = _compile(path_or_xml)
    _refuse_unsupported(m)
    T = mujoco.mjtObj
    JT = mujoco.mjtJoint
    bnames = _names(m, T.mjOBJ_BODY, m.nbody)[1:]
    parent = tuple(int(p) - 1 for p in m.body_parentid[1:])
    nb = m.nbody - 1
    mass = np.array(m.body_mass[1:], dtype=np.float64)
    com = np.array(m.body_ipos[1:], dtype=np.float64)
    inertia = np.zeros((nb, 3, 3))
    # MuJoCo's compiler marks inertial frames that coincide with the body frame up to its
    # tolerance (body_sameframe) and then ignores ipos and/or iquat in every computation;
    # import what MuJoCo simulates, not the residue of its inertia diagonalisation.
    same = getattr(m, "body_sameframe", None)
    same_body = int(getattr(mujoco.mjtSameFrame, "mjSAMEFRAME_BODY", 1))
    same_rot = int(getattr(mujoco.mjtSameFrame, "mjSAMEFRAME_BODYROT", 3))
    for i in range(nb):
        sf = None if same is None else int(same[i + 1])
        if sf == same_body:
            com[i] = 0.0
        if sf in (same_body, same_rot):
            Ri = np.eye(3)
        else:
            Ri = np.zeros(9)
            mujoco.mju_quat2Mat(Ri, m.body_iquat[i + 1])
            Ri = Ri.reshape(3, 3)
        inertia[i] = Ri @ np.diag(m.body_inertia[i + 1]) @ Ri.T
    jnames = _names(m, T.mjOBJ_JOINT, m.njnt)
    joints, joint_body = [], []
    for j in range(m.njnt):
        t = m.jnt_type[j]
        b = int(m.jnt_bodyid[j]) - 1
        adr = m.jnt_qposadr[j]
        axis = np.array(m.jnt_axis[j], dtype=np.float64)
        anchor = np.array(m.jnt_pos[j], dtype=np.float64)
        if t == JT.mjJNT_HINGE:
            joints.append(Hinge(jnames[j], axis, anchor, np.float64(m.qpos0[adr])))
        elif t == JT.mjJNT_SLIDE:
            joints.append(Slide(jnames[j], axis, anchor, np.float64(m.qpos0[adr])))
        elif t == JT.mjJNT_BALL:
            joints.append(Ball(jnames[j], anchor))
        elif t == JT.mjJNT_FREE:
            joints.append(Free(jnames[j]))
        else:  # pragma: no cover - MuJoCo has no other joint types today
            raise NotImplementedError(f"MJCF joint type {t} of joint '{jnames[j]}'")
        joint_body.append(b)
    snames = _names(m, T.mjOBJ_SITE, m.nsite)
    site_body = [int(b) - 1 for b in m.site_bodyid]
    keep = [k for k in range(m.nsite) if site_body[k] >= 0]
    skel = Skeleton(
        body_names=tuple(bnames),
        parent=parent,
        joints=tuple(joints),
        joint_body=tuple(joint_body),
        mass=mass,
        com=com,
        inertia=inertia,
        body_pos=np.array(m.body_pos[1:], dtype=np.float64),
        body_quat=np.array(m.body_quat[1:], dtype=np.float64),
        marker_names=tuple(snames[k] for k in keep),
        marker_body=tuple(site_body[k] for k in keep),
        marker_pos=np.array(m.site_pos[keep], dtype=np.float64).reshape(-1, 3),
        gravity=_gravity(m),
    )
    if skel.nq != m.nq or skel.nv != m.nv:  # pragma: no cover - guards the layout contract
        raise AssertionError(f"layout mismatch: nq {skel.nq} vs {m.nq}, nv {skel.nv} vs {m.nv}")
    if warn:
        rep = import_report(m)
        if rep.not_imported:
            warnings.warn(rep.summary(), UserWarning, stacklevel=2)
    return skel


def to_mjcf(
    skel: Skeleton,
    *,
    model_name: str = "jaxbio",
    geoms: bool = True,
    contacts: Mapping[str, ArrayLike] | None = None,
    contact_radius: float = 0.02,
    floor: float | None = None,
    friction: float = 0.8,
    options: Mapping[str, str] | None = None,
) -> str:
    """An MJCF document of ``skel``, for MuJoCo / MJX simulation of the same rigid bodies.

    The inverse of :func:`load_mjcf` for skeletons of Hinge, Slide, Ball and Free joints:
    ``load_mjcf(to_mjcf(skel))`` gives back the bodies, joints (with their ``ref``), inertias,
    frames, markers (as sites) and gravity, and MuJoCo's rigid-body dynamics of the written
    model equal jaxbio's (MuJoCo lists sites body by body, so markers come back in that
    order). Inertias are written in the body frame (``fullinertia``), so MuJoCo
    re-diagonalises them. Actuators and muscles are not part of a Skeleton and are not
    written; drive the model through ``qfrc_applied`` (generalised forces in jaxbio's and
    MuJoCo's common qvel layout).

    For forward simulation with ground contact, ``contacts`` puts massless collision spheres
    on bodies and ``floor`` a plane normal to gravity; only sphere-floor pairs collide
    (``contype``/``conaffinity`` bits), so segments never collide with each other. Read
    the contact forces of a simulated instant back as jaxbio loads with
    :func:`mujoco_external_loads` (MuJoCo C) or :func:`mjx_external_loads` (MJX).

    Args:
        skel: the skeleton (concrete arrays; any float dtype).
        model_name: the ``<mujoco model=...>`` name.
        geoms: add a non-colliding capsule from each body's origin to each child's, and a
            sphere at its CoM, for viewing only (``contype = conaffinity = 0``, no mass).
        contacts: body name -> sphere centres in that body's frame [m], shape (k, 3) or (3,).
        contact_radius: radius of the contact spheres [m].
        floor: height of the floor plane along minus gravity [m] (``None``: no floor).
        friction: sliding friction coefficient of the contacts (torsional 0.005, rolling
            1e-4, MuJoCo's defaults).
        options: extra attributes of ``<option>`` (e.g. ``{"timestep": "0.001",
            "tolerance": "1e-10"}``); ``gravity`` comes from the skeleton.

    Returns:
        The MJCF text.

    Raises:
        NotImplementedError: a joint MuJoCo has no counterpart for (e.g. an OpenSim
            ``CustomJoint``), naming the joint.
        ValueError: an unknown body in ``contacts``, centres of the wrong shape or not
            finite, a non-positive radius or negative friction, a floor without gravity.
    """
    import xml.etree.ElementTree as ET

    for j in skel.joints:
        if not isinstance(j, Hinge | Slide | Ball | Free):
            raise NotImplementedError(
                f"joint '{j.name}' is a {type(j).__name__}; MJCF export supports Hinge, Slide, "
                "Ball and Free joints"
            )

    def fmt(a) -> str:
        return " ".join(f"{float(x):.17g}" for x in np.ravel(np.asarray(a, dtype=np.float64)))

    spheres = _contact_spheres(skel, contacts, contact_radius, friction)
    frictions = fmt([friction, 0.005, 0.0001])  # sliding, torsional, rolling
    g = np.asarray(skel.gravity, dtype=np.float64)
    if floor is not None:
        if not np.isfinite(floor):
            raise ValueError(f"`floor` must be a finite height [m], got {floor}")
        if not np.linalg.norm(g) > 0:
            raise ValueError(
                f"`floor` needs gravity to define 'down', but the skeleton's gravity is {g}"
            )
    opts = {str(k): str(v) for k, v in (options or {}).items()}
    if "gravity" in opts:
        raise ValueError("`options` must not set 'gravity': it comes from the skeleton")
    root = ET.Element("mujoco", {"model": model_name})
    ET.SubElement(root, "compiler", {"angle": "radian", "inertiafromgeom": "false"})
    ET.SubElement(root, "option", {"gravity": fmt(skel.gravity), **opts})
    if geoms:
        default = ET.SubElement(root, "default")
        ET.SubElement(
            default, "geom", {"contype": "0", "conaffinity": "0", "group": "1", "mass": "0"}
        )
    world = ET.SubElement(root, "worldbody")
    if floor is not None:
        up = -g / np.linalg.norm(g)
        ET.SubElement(
            world,
            "geom",
            {
                "name": "floor",
                "type": "plane",
                "size": "0 0 1",
                "pos": fmt(up * float(floor)),
                "zaxis": fmt(up),
                "contype": "1",
                "conaffinity": "2",
                "friction": frictions,
                "group": "0",
            },
        )
    elems = {}
    for i, name in enumerate(skel.body_names):
        parent = world if skel.parent[i] < 0 else elems[skel.parent[i]]
        el = ET.SubElement(
            parent,
            "body",
            {"name": name, "pos": fmt(skel.body_pos[i]), "quat": fmt(skel.body_quat[i])},
        )
        elems[i] = el
        for j, b in zip(skel.joints, skel.joint_body, strict=True):
            if b != i:
                continue
            if isinstance(j, Free):
                ET.SubElement(el, "freejoint", {"name": j.name})
            elif isinstance(j, Ball):
                ET.SubElement(el, "joint", {"name": j.name, "type": "ball", "pos": fmt(j.anchor)})
            else:
                ET.SubElement(
                    el,
                    "joint",
                    {
                        "name": j.name,
                        "type": "hinge" if isinstance(j, Hinge) else "slide",
                        "axis": fmt(j.axis),
                        "pos": fmt(j.anchor),
                        "ref": fmt(j.ref),
                    },
                )
        J = np.asarray(skel.inertia[i], dtype=np.float64)
        if float(skel.mass[i]) == 0.0 and not J.any():
            continue  # a massless body (e.g. a marker cluster welded to a segment)
        ET.SubElement(
            el,
            "inertial",
            {
                "pos": fmt(skel.com[i]),
                "mass": fmt(skel.mass[i]),
                "fullinertia": fmt([J[0, 0], J[1, 1], J[2, 2], J[0, 1], J[0, 2], J[1, 2]]),
            },
        )
    if geoms:
        for i in range(len(skel.body_names)):
            m = float(skel.mass[i])
            r = 0.02 + 0.03 * min(1.0, (m / 10.0) ** (1 / 3)) if m > 0 else 0.01
            ET.SubElement(
                elems[i], "geom", {"type": "sphere", "size": fmt(r), "pos": fmt(skel.com[i])}
            )
            p = skel.parent[i]
            d = np.asarray(skel.body_pos[i], dtype=np.float64)
            if p >= 0 and np.linalg.norm(d) > 1e-6:
                ET.SubElement(
                    elems[p],
                    "geom",
                    {"type": "capsule", "size": "0.015", "fromto": fmt(np.r_[np.zeros(3), d])},
                )
    for i, centres in spheres.items():
        for k, c in enumerate(centres):
            ET.SubElement(
                elems[i],
                "geom",
                {
                    "name": f"{skel.body_names[i]}_contact{k}",
                    "type": "sphere",
                    "size": fmt(contact_radius),
                    "pos": fmt(c),
                    "contype": "2",
                    "conaffinity": "1",
                    "mass": "0",
                    "friction": frictions,
                    "group": "2",
                },
            )
    for k, name in enumerate(skel.marker_names):
        ET.SubElement(
            elems[skel.marker_body[k]],
            "site",
            {"name": name, "pos": fmt(skel.marker_pos[k]), "size": "0.008"},
        )
    ET.indent(root)
    return ET.tostring(root, encoding="unicode") + "\n"


def _contact_spheres(skel, contacts, radius, friction) -> dict[int, np.ndarray]:
    """Validated ``to_mjcf`` contact spheres: body index -> (k, 3) centres."""
    if not (np.isfinite(radius) and radius > 0):
        raise ValueError(f"`contact_radius` must be a positive length [m], got {radius}")
    if not (np.isfinite(friction) and friction >= 0):
        raise ValueError(f"`friction` must be a non-negative coefficient, got {friction}")
    out = {}
    for name, centres in (contacts or {}).items():
        if name not in skel.body_names:
            raise ValueError(
                f"`contacts`: no body named '{name}' in the skeleton (bodies: "
                f"{', '.join(skel.body_names)})"
            )
        c = np.asarray(centres, dtype=np.float64)
        if c.ndim == 1:
            c = c[None]
        if c.ndim != 2 or c.shape[1] != 3:
            raise ValueError(
                f"`contacts['{name}']` must be sphere centres of shape (k, 3) or (3,), got "
                f"{np.shape(centres)}"
            )
        if not np.isfinite(c).all():
            raise ValueError(f"`contacts['{name}']` holds non-finite centres: {c.tolist()}")
        out[skel.body_names.index(name)] = c
    return out


def _mujoco_body_ids(names_to_id, skel) -> np.ndarray:
    ids = []
    for name in skel.body_names:
        i = names_to_id(name)
        if i < 0:
            raise ValueError(
                f"`model` has no body named '{name}' (a body of `skel`): the MuJoCo model "
                "must come from this skeleton (e.g. `to_mjcf(skel)`)"
            )
        ids.append(i)
    return np.asarray(ids)


def _cfrc_loads(cfrc, point):
    """One load per body from MuJoCo's ``cfrc_ext`` rows (torque, force) about ``point``."""
    from ..loads import ExternalLoads

    return ExternalLoads(tuple(range(cfrc.shape[0])), cfrc[:, 3:], point, cfrc[:, :3])


def mujoco_external_loads(model, data, skel: Skeleton):
    """The external wrenches MuJoCo applies to each body at one instant, as jaxbio loads.

    Contact forces, ``xfrc_applied`` and equality-constraint forces on every body of
    ``skel`` (MuJoCo's ``cfrc_ext``, from ``mj_rnePostConstraint``), one load per body, the
    force acting at the body's subtree centre of mass with its moment about that point as
    the free moment. With them, ``jaxbio.inverse_dynamics(skel, data.qpos, data.qvel,
    data.qacc, loads).tau`` equals what MuJoCo's equations of motion balance:
    ``M qacc + c - J^T f_contact``, i.e. ``qfrc_applied + qfrc_actuator + qfrc_passive``
    up to the constraint solver's tolerance.

    Args:
        model: a ``mujoco.MjModel`` whose bodies carry the names of ``skel``'s.
        data: its ``mujoco.MjData`` after ``mj_forward`` (the contacts and constraint forces
            of the current state; after ``mj_step`` they belong to the previous state).
            Only ``cacc``, ``cfrc_int`` and ``cfrc_ext`` are written.
        skel: the skeleton the model was made from.

    Returns:
        :class:`jaxbio.ExternalLoads` with one load per body of ``skel``, float64.
    """
    import mujoco

    if not isinstance(model, mujoco.MjModel) or not isinstance(data, mujoco.MjData):
        raise TypeError(
            f"`model`, `data` must be a mujoco.MjModel and its mujoco.MjData, got "
            f"{type(model).__name__}, {type(data).__name__} (for MJX use mjx_external_loads)"
        )
    ids = _mujoco_body_ids(lambda n: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, n), skel)
    mujoco.mj_rnePostConstraint(model, data)
    return _cfrc_loads(
        np.array(data.cfrc_ext[ids]), np.array(data.subtree_com[model.body_rootid[ids]])
    )


def mjx_external_loads(model, data, skel: Skeleton):
    """:func:`mujoco_external_loads` for MJX: jit- and vmap-able over ``data``.

    Args:
        model: the ``mjx.Model`` (``mjx.put_model`` of a model made from ``skel``).
        data: an ``mjx.Data`` after ``mjx.forward`` (batched or not: use under ``jax.vmap``
            for a batch).
        skel: the skeleton the model was made from.

    Returns:
        :class:`jaxbio.ExternalLoads` with one load per body of ``skel``, in ``data``'s
        dtype.
    """
    import mujoco
    from mujoco import mjx

    if not isinstance(model, mjx.Model):
        raise TypeError(
            f"`model` must be an mjx.Model, got {type(model).__name__} (for MuJoCo C use "
            "mujoco_external_loads)"
        )
    ids = _mujoco_body_ids(lambda n: mjx.name2id(model, mujoco.mjtObj.mjOBJ_BODY, n), skel)
    d = mjx.rne_postconstraint(model, data)
    # MJX 3.3+ keeps cfrc_ext with its JAX implementation's fields (the public attribute
    # is deprecated there).
    impl = getattr(d, "_impl", None)
    cf = (impl.cfrc_ext if hasattr(impl, "cfrc_ext") else d.cfrc_ext)[ids]
    return _cfrc_loads(cf, d.subtree_com[np.asarray(model.body_rootid)[ids]])
