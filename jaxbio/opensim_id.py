"""Inverse dynamics of a recorded trial as OpenSim's InverseDynamicsTool computes it.

This is the pipeline behind ``jaxbio id``. In a notebook (float64 is needed for OpenSim-level
agreement and is switched on by the application, not by the library)::

    import jax; jax.config.update("jax_enable_x64", True)
    from jaxbio.io.opensim import load_osim_with_info
    from jaxbio import opensim_id as oid

    model = load_osim_with_info("subject_scaled.osim")
    trial = oid.load_id_inputs(model, "ik.mot", "external_loads.xml")
    q, qd, qdd, times = oid.preprocess(model, trial, cutoff_hz=6.0, time_range=(0.5, 2.0))
    loads = oid.external_loads(model, trial, times, q)
    result = oid.run_inverse_dynamics(model, q, qd, qdd, loads, joint_frames=True)
    oid.write_id_sto("id.sto", result, model, times)
    oid.write_joint_reactions("reactions.sto", result, model, times, frame="child")

What OpenSim 4.6 does (``InverseDynamicsTool::run``, ``InverseDynamicsSolver``,
``ExternalForce::computeForce``, ``DynamicsTool::disableModelForces``) and how it is matched:

1. **Coordinates**: padded, low-pass filtered (third-order Butterworth, both directions),
   converted to radians (rotational coordinates only; coupled ones stay as written), fitted by
   natural quintic splines; ``q``, ``qd`` and ``qdd`` are the splines and their derivatives at
   the rows of the processed table between the start and end times. All of this is
   :mod:`jaxbio.osim_preprocess`; :func:`preprocess` also offers Butterworth + finite
   differences (``method="butterworth_fd"``). A coordinate without a column in the file is
   held at its default value with zero speed and acceleration (OpenSim's ``Constant``); this
   is reported with a warning. Columns match by coordinate name (also
   ``/jointset/<joint>/<coordinate>/value``). A dependent coordinate of an enforced
   ``CoordinateCouplerConstraint`` that has no column is computed from the coupler instead of
   being held at its default (a deliberate, reported deviation).
2. **External loads**: every ``ExternalForce`` column is interpolated at the frame times by a
   natural cubic spline (:func:`jaxbio.osim_preprocess.interpolate_like_opensim`). Force and
   torque are expressed in ``force_expressed_in_body``, the point in
   ``point_expressed_in_body`` (ground or a body, whose pose at each frame comes from forward
   kinematics); without a point identifier the force acts at the origin of the body it is
   applied to. Everything is converted into jaxbio's z-up world with
   :func:`jaxbio.io.opensim.osim_to_world`. OpenSim 4 ignores
   ``external_loads_model_kinematics_file``; so does jaxbio (with a warning).
3. **Model forces**: OpenSim's solver includes every force of the model's ForceSet that is
   not excluded (``forces_to_exclude``: force or group names, or the keywords ``All``,
   ``Actuators``, ``Muscles``, case-insensitive). jaxbio models none of them, so
   :func:`check_model_forces` refuses a run in which any would act, naming them. The exception
   are coordinate, point, torque and point-to-point actuators in a model without
   controllers: their control is zero, so they apply no force (checked against OpenSim).
4. **Solver**: OpenSim's solver ignores constraints and reports a generalised force for every
   coordinate, locked and coupled ones included; :func:`jaxbio.dynamics.inverse_dynamics` on
   ``(q, qd, qdd)`` gives the same numbers. Gravity is the model's. All frames are computed
   in one jitted, vmapped call. Models with Ball or Free joints are refused: for those OpenSim
   sets its speeds (angular velocities) to the time derivatives of the Euler angles.
5. **Output**: the ``.sto`` has OpenSim's columns: ``time``, then ``<coordinate>_moment``
   (N m) for rotational coordinates and ``<coordinate>_force`` (N) for all others (coupled
   included), in OpenSim's multibody (mobility) order.

Joint reactions (:func:`joint_reactions`, :func:`write_joint_reactions`): for every OpenSim
joint, the force and moment that the parent body exerts on the child body across the joint,
the moment taken about the joint centre (the origin of the joint's child frame, fixed in the
child body), expressed in ground (OpenSim's y-up axes), in the child body frame or in the
parent body frame, with the joint centre's position in that frame. Columns are named like
OpenSim's JointReaction analysis: ``<joint>_on_<child>_in_<frame>_fx ... _mz, _px ... _pz``.
These are the net loads transmitted by the joint, the joint's own generalised forces (the
inverse-dynamics moments) included: the internal effort of the method of fictitious
sections. OpenSim's JointReaction analysis reports mobilizer reaction forces of a simulation
with actuators, which need not contain the joint's actuation; the numbers are therefore
comparable only where that actuation is zero. A body attached by a SliderJoint or a
WeldJoint has its joint centre reported at the body origin (the loader keeps no child offset
for those). The ``joints_to_report_body_forces`` file of the OpenSim tool (its pseudo-inverse
"equivalent body forces") is not produced; :func:`settings_from_setup` says so.
"""

import math
import os
import time
import warnings
import xml.etree.ElementTree as ET
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._xla import FAST_COMPILE_CANDIDATES, compile_first_accepted
from .dynamics import inverse_dynamics
from .io.opensim import (
    OsimJointTransform,
    OsimModelInfo,
    expand_coupled_motion,
    load_osim_with_info,
    osim_to_world,
    world_to_osim,
)
from .io.opensim_files import Table, coordinates_to_radians, read_table, write_sto
from .io.opensim_setup import (
    ExternalLoadSeries,
    ExternalLoadsSetup,
    external_loads_over_time,
    read_external_loads,
    read_id_setup,
)
from .joints import CustomJoint, Hinge
from .kinematics import forward_kinematics
from .loads import ExternalLoads
from .osim_preprocess import interpolate_like_opensim, opensim_id_times, prepare_coordinates
from .skeleton import Skeleton

__all__ = [
    "IDInputs",
    "IDRun",
    "IDSettings",
    "InverseDynamicsTrajectory",
    "OsimModel",
    "REACTION_FRAMES",
    "check_model_forces",
    "compile_inverse_dynamics",
    "external_loads",
    "generalized_force_labels",
    "joint_reactions",
    "load_id_inputs",
    "preprocess",
    "run_id_tool",
    "run_inverse_dynamics",
    "settings_from_setup",
    "write_id_sto",
    "write_joint_reactions",
]

OsimModel = tuple[Skeleton, OsimModelInfo]
"""What :func:`jaxbio.io.opensim.load_osim_with_info` returns: ``(skeleton, info)``."""

REACTION_FRAMES = ("ground", "parent", "child")

# Compiler options for fast compilation, tried in order (jaxbio._xla): the whole-trial program
# compiles about three times faster than with the defaults; the numbers agree with a default
# compilation to ~1e-16 relative and one call over 600 frames still takes well under a tenth
# of a second.
_FAST_COMPILE = FAST_COMPILE_CANDIDATES

# Actuators whose force is control x optimal force: zero without a controller.
_ZERO_CONTROL_ACTUATORS = {
    "CoordinateActuator",
    "PointActuator",
    "TorqueActuator",
    "PointToPointActuator",
}
_ACTUATOR_TAGS = _ZERO_CONTROL_ACTUATORS | {
    "ActivationCoordinateActuator",
    "BodyActuator",
    "PathActuator",
    "McKibbenActuator",
    "ClutchedPathSpring",
    "SpringGeneralizedForce_Actuator",
}


def _unpack(model) -> OsimModel:
    if (
        not isinstance(model, tuple)
        or len(model) != 2
        or not isinstance(model[0], Skeleton)
        or not isinstance(model[1], OsimModelInfo)
    ):
        raise TypeError(
            "`model` must be the (Skeleton, OsimModelInfo) pair returned by "
            f"jaxbio.io.opensim.load_osim_with_info, got {type(model).__name__}"
        )
    skel, info = model
    if skel.nq != skel.nv or skel.nq != len(info.coordinates):
        raise ValueError(
            f"`model` has nq = {skel.nq}, nv = {skel.nv} and {len(info.coordinates)} "
            "coordinates; OpenSim inverse dynamics needs one speed per coordinate"
        )
    return skel, info


# ---------------------------------------------------------------------------------------------
# inputs
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class IDInputs:
    """The recorded inputs of one inverse-dynamics run, on the host, before pre-processing.

    Attributes:
        coordinates_file: the coordinates table read.
        time: its time column [s], (nrow,).
        q: coordinates in jaxbio ``q`` order, rotational ones in radians, (nrow, nq); a
            coordinate without a column holds its default value.
        in_file: whether each coordinate has a column in the file, (nq,).
        external_loads: the ExternalLoads setup, or None.
        load_time: time column of the external-load data [s], (nload_row,), or None.
        load_series: the sampled force, point and torque of each ExternalForce (OpenSim
            ground axes or the frames the setup names), in setup order.
    """

    coordinates_file: Path
    time: np.ndarray
    q: np.ndarray
    in_file: tuple[bool, ...]
    external_loads: ExternalLoadsSetup | None = None
    load_time: np.ndarray | None = None
    load_series: tuple[ExternalLoadSeries, ...] = ()

    @property
    def missing(self) -> tuple[int, ...]:
        """``q`` indices of the coordinates without a column in the file."""
        return tuple(i for i, f in enumerate(self.in_file) if not f)


def _coordinate_columns(table: Table, names: Sequence[str]) -> dict[str, int]:
    """Column of each coordinate: its name, or ``.../<name>/value``."""
    out: dict[str, int] = {}
    wanted = set(names)
    for j, lab in enumerate(table.labels):
        name = lab
        if lab not in wanted and lab.endswith("/value"):
            name = lab[: -len("/value")].rpartition("/")[2]
        if name not in wanted:
            continue
        if name in out:
            raise ValueError(
                f"{table.name or 'coordinates file'}: coordinate '{name}' has two columns, "
                f"'{table.labels[out[name]]}' and '{lab}'"
            )
        out[name] = j
    return out


def _first_bad(x: np.ndarray) -> int:
    return int(np.argmax(~np.isfinite(x)))


def load_id_inputs(
    model,
    coordinates_file: str | os.PathLike,
    external_loads_file: str | os.PathLike | None = None,
    *,
    missing_coordinates: str = "default",
) -> IDInputs:
    """Read the coordinates (and external loads) of a trial for OpenSim-style inverse dynamics.

    Args:
        model: ``(skeleton, info)`` from :func:`jaxbio.io.opensim.load_osim_with_info`.
        coordinates_file: ``.mot``/``.sto`` with one column per coordinate (IK output);
            ``inDegrees=yes`` converts rotational coordinates to radians (OpenSim's rule).
        external_loads_file: OpenSim ``ExternalLoads`` XML, or None for no loads.
        missing_coordinates: ``"default"`` (OpenSim: a coordinate without a column is held
            at its default value, with a warning) or ``"error"``.

    Returns:
        :class:`IDInputs`.

    Raises:
        FileNotFoundError: a file (coordinates, loads XML, its data file) does not exist.
        ValueError: NaN in a used column, missing coordinates with ``"error"``, an
            ExternalForce on an unknown body or frame, or load columns that do not match.
    """
    skel, info = _unpack(model)
    _check_joint_kinds(info)
    if missing_coordinates not in ("default", "error"):
        raise ValueError(
            f"`missing_coordinates` must be 'default' or 'error', got {missing_coordinates!r}"
        )
    path = Path(coordinates_file)
    if not path.is_file():
        raise FileNotFoundError(f"coordinates file not found: '{path}'")
    table = read_table(path)
    names = info.coordinate_names
    cols = _coordinate_columns(table, names)
    if not cols:
        raise ValueError(
            f"{path}: no column names a coordinate of model '{info.name}'; columns are "
            f"{list(table.labels)[:12]}..., coordinates are {list(names)[:12]}..."
        )
    motion = {c.name: c.motion_type for c in info.coordinates}
    # convert the columns under their coordinate names so that OpenSim's rule applies
    sub = Table(
        labels=tuple(names[i] for i in range(len(names)) if names[i] in cols),
        data=table.data[:, [cols[n] for n in names if n in cols]],
        time=table.time,
        in_degrees=table.in_degrees,
        name=table.name,
    )
    sub = coordinates_to_radians(sub, motion)
    q = np.tile(np.asarray(info.default_q, dtype=float), (table.nrow, 1))
    for k, n in enumerate(sub.labels):
        col = sub.data[:, k]
        if not np.all(np.isfinite(col)):
            r = _first_bad(col)
            raise ValueError(
                f"{path}: column '{table.labels[cols[n]]}' holds NaN or inf (first at row {r}, "
                f"t = {table.time[r]:g} s); fill gaps before inverse dynamics"
            )
        q[:, info.q_index(n)] = col
    in_file = tuple(n in cols for n in names)
    _check_couplers(info, q, in_file, path)
    missing = [n for n in names if n not in cols]
    if missing:
        if missing_coordinates == "error":
            raise ValueError(f"{path}: no column for coordinates {missing}")
        dep = set(names[i] for i in info.dependent_indices)
        held = [n for n in missing if n not in dep]
        coupled = [n for n in missing if n in dep]
        if held:
            warnings.warn(
                f"{path}: no column for coordinates {held}; they are held at their default "
                "values (zero speed and acceleration), as OpenSim does",
                stacklevel=2,
            )
        if coupled:
            warnings.warn(
                f"{path}: no column for coupled coordinates {coupled}; they are computed from "
                "their CoordinateCouplerConstraints (OpenSim would hold them at their "
                "defaults)",
                stacklevel=2,
            )
    ext, load_time, series = None, None, ()
    if external_loads_file is not None:
        ext, load_time, series = _read_loads(skel, Path(external_loads_file))
    return IDInputs(
        coordinates_file=path,
        time=np.asarray(table.time, dtype=float),
        q=q,
        in_file=in_file,
        external_loads=ext,
        load_time=load_time,
        load_series=series,
    )


def _check_couplers(info: OsimModelInfo, q: np.ndarray, in_file, path: Path) -> None:
    """Warn when a dependent coordinate's column disagrees with its coupler.

    OpenSim uses such a column as it is (and reads a coupled coordinate without degree
    conversion, so an IK file in degrees makes it wrong by a factor 180/pi); so does jaxbio.
    """
    for c in info.couplers:
        if not (c.enforced and in_file[c.dependent_index] and in_file[c.independent_index]):
            continue
        want = np.asarray(
            jax.vmap(lambda x, c=c: c.scale_factor * c.function(x))(
                jnp.asarray(q[:, c.independent_index])
            )
        )
        err = float(np.max(np.abs(q[:, c.dependent_index] - want)))
        if err > 1e-3:
            warnings.warn(
                f"{path}: column '{c.dependent}' differs from its CoordinateCouplerConstraint "
                f"'{c.name}' by up to {err:.3g} (OpenSim does not convert coupled coordinates "
                "from degrees: the file may hold degrees); it is used as written, as OpenSim "
                "does",
                stacklevel=3,
            )


def _read_loads(skel: Skeleton, path: Path):
    if not path.is_file():
        raise FileNotFoundError(f"external loads file not found: '{path}'")
    ext = read_external_loads(path)
    if ext.datafile is None:
        raise ValueError(f"{path}: the ExternalLoads names no <datafile>")
    if not ext.datafile.is_file():
        raise FileNotFoundError(
            f"{path}: the external load data file '{ext.datafile}' does not exist"
        )
    if ext.external_loads_model_kinematics_file is not None:
        warnings.warn(
            f"{path}: external_loads_model_kinematics_file is ignored (OpenSim 4 ignores it "
            "too): points are interpolated in the frames the ExternalForces name",
            stacklevel=3,
        )
    bodies = set(skel.body_names)
    for f in ext.forces:
        for what, frame in (
            ("applied_to_body", f.applied_to_body),
            ("force_expressed_in_body", f.force_expressed_in_body),
            ("point_expressed_in_body", f.point_expressed_in_body),
        ):
            if frame != "ground" and frame not in bodies:
                raise ValueError(
                    f"{path}: ExternalForce '{f.name}' has {what} '{frame}', which is not a body "
                    f"of the model; bodies are {list(skel.body_names)}"
                )
    table = read_table(ext.datafile)
    series = external_loads_over_time(ext, table)
    kept = []
    for s in series:
        for what, arr in (("force", s.force), ("point", s.point), ("torque", s.torque)):
            if not np.all(np.isfinite(arr)):
                r = int(np.argmax(~np.all(np.isfinite(arr), axis=1)))
                raise ValueError(
                    f"{ext.datafile}: the {what} of ExternalForce '{s.name}' holds NaN or inf "
                    f"(first at row {r}, t = {table.time[r]:g} s)"
                )
        if s.body == "ground":
            warnings.warn(
                f"{path}: ExternalForce '{s.name}' is applied to ground and has no effect",
                stacklevel=3,
            )
            continue
        kept.append(s)
    return ext, np.asarray(table.time, dtype=float), tuple(kept)


# ---------------------------------------------------------------------------------------------
# pre-processing
# ---------------------------------------------------------------------------------------------


def preprocess(
    model,
    inputs: IDInputs,
    cutoff_hz: float | None = None,
    time_range: tuple[float, float] = (-math.inf, math.inf),
    *,
    method: str = "opensim",
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Coordinates, speeds and accelerations at the frames OpenSim's tool reports.

    Args:
        model: ``(skeleton, info)``.
        inputs: from :func:`load_id_inputs`.
        cutoff_hz: low-pass cutoff [Hz]; None or negative: no filtering (OpenSim's -1).
        time_range: ``(start, end)`` [s], OpenSim's ``time_range``.
        method: ``"opensim"`` (pad, third-order IIR, quintic splines; frames are the rows
            of the processed table, see :func:`jaxbio.osim_preprocess.opensim_id_times`) or
            ``"butterworth_fd"`` (zero-phase fourth-order Butterworth and second-order finite
            differences at the file's rows within ``time_range``).

    Returns:
        ``(q, qd, qdd, times)``: (nframe, nq) each in radians / metres and per second, and
        the frame times (nframe,).

    Raises:
        ValueError: on a bad method or time range, no frame in the range, or non-uniform
            times with ``"butterworth_fd"``.
    """
    skel, info = _unpack(model)
    if len(time_range) != 2 or not float(time_range[0]) <= float(time_range[1]):
        raise ValueError(f"`time_range` must be (start, end) with start <= end, got {time_range}")
    t = inputs.time
    cut = None if cutoff_hz is None or cutoff_hz < 0 else float(cutoff_hz)
    used = [i for i, f in enumerate(inputs.in_file) if f]
    if method == "opensim":
        times = opensim_id_times(t, cut, (float(time_range[0]), float(time_range[1])))
        qs, qds, qdds = prepare_coordinates(t, inputs.q[:, used], cut, "opensim", times=times)
    elif method == "butterworth_fd":
        qs, qds, qdds = prepare_coordinates(t, inputs.q[:, used], cut, "butterworth_fd")
        tol = 1e-9 * max(1.0, float(np.abs(t).max()))
        keep = (t >= float(time_range[0]) - tol) & (t <= float(time_range[1]) + tol)
        if not keep.any():
            raise ValueError(
                f"no coordinate row lies in `time_range` {time_range}; the file covers "
                f"{t[0]:g} to {t[-1]:g} s"
            )
        times, qs, qds, qdds = t[keep].copy(), qs[keep], qds[keep], qdds[keep]
    else:
        raise ValueError(f"`method` must be 'opensim' or 'butterworth_fd', got {method!r}")
    lo, hi = float(time_range[0]), float(time_range[1])
    step = float(np.median(np.diff(t))) if t.shape[0] > 1 else 0.0
    if (math.isfinite(lo) and lo < t[0] - step) or (math.isfinite(hi) and hi > t[-1] + step):
        warnings.warn(
            f"`time_range` ({lo:g}, {hi:g}) s reaches beyond the coordinates ({t[0]:g} to "
            f"{t[-1]:g} s); frames are reported from {times[0]:g} to {times[-1]:g} s, as OpenSim "
            "clamps the range to the data",
            stacklevel=2,
        )
    if times[0] < t[0] - 0.5 * step or times[-1] > t[-1] + 0.5 * step:
        warnings.warn(
            f"frames run from {times[0]:g} to {times[-1]:g} s, beyond the coordinates "
            f"({t[0]:g} to {t[-1]:g} s): with filtering and an open time range OpenSim reports "
            "the padded rows too; give a time range to keep to the data",
            stacklevel=2,
        )
    n = times.shape[0]
    q = np.tile(np.asarray(info.default_q, dtype=float), (n, 1))
    qd = np.zeros((n, skel.nv))
    qdd = np.zeros((n, skel.nv))
    q[:, used], qd[:, used], qdd[:, used] = qs, qds, qdds
    dep_missing = [i for i in info.dependent_indices if not inputs.in_file[i]]
    if dep_missing:
        expand = jax.jit(jax.vmap(lambda a, b, c: expand_coupled_motion(info, a, b, c)))
        qe, qde, qdde = (np.asarray(x) for x in expand(q, qd, qdd))
        q[:, dep_missing] = qe[:, dep_missing]
        qd[:, dep_missing] = qde[:, dep_missing]
        qdd[:, dep_missing] = qdde[:, dep_missing]
    return q, qd, qdd, np.asarray(times, dtype=float)


# ---------------------------------------------------------------------------------------------
# external loads
# ---------------------------------------------------------------------------------------------


def _body_poses(skel: Skeleton, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    params, static = eqx.partition(skel, eqx.is_array)

    def one(p, qq):
        kin = forward_kinematics(eqx.combine(p, static), qq)
        return kin.rotation, kin.position

    R, p = jax.jit(jax.vmap(one, in_axes=(None, 0)))(params, jnp.asarray(q))
    return np.asarray(R), np.asarray(p)


def external_loads(model, inputs: IDInputs, times, q=None) -> ExternalLoads | None:
    """ExternalForces of the trial as jaxbio loads at each frame, in world frame.

    Each series is interpolated at ``times`` as OpenSim does (natural cubic spline, linear
    beyond the data). Vectors expressed in ground are rotated into the world
    (:func:`jaxbio.io.opensim.osim_to_world`); vectors and points expressed in a body are
    mapped with that body's pose at each frame (``R_world_body v`` and
    ``p_body + R_world_body p``; body frames keep OpenSim's axes).

    Args:
        model: ``(skeleton, info)``.
        inputs: from :func:`load_id_inputs`.
        times: frame times [s], (nframe,).
        q: coordinates at ``times`` (nframe, nq); needed only when a force, torque or point is
            expressed in a body.

    Returns:
        :class:`jaxbio.ExternalLoads` with a leading frame axis ((nframe, nload, 3) arrays),
        or None when the trial has no external forces.

    Raises:
        ValueError: if ``q`` is needed but missing or of the wrong shape.
    """
    skel, _ = _unpack(model)
    if not inputs.load_series:
        return None
    tq = np.asarray(times, dtype=float)
    if tq.ndim != 1:
        raise ValueError(f"`times` must have shape (nframe,), got {tq.shape}")
    lt = inputs.load_time
    # OpenSim's resampled frame grid may start a few microseconds before the data: only
    # extrapolation by more than half a load sample is worth a warning
    tol = 0.5 * float(np.median(np.diff(lt))) if lt.shape[0] > 1 else 0.0
    outside = (tq < lt[0] - tol) | (tq > lt[-1] + tol)
    if outside.any():
        warnings.warn(
            f"{int(outside.sum())} frame(s) between {tq[outside].min():g} and "
            f"{tq[outside].max():g} s lie outside the external-load data ({lt[0]:g} to "
            f"{lt[-1]:g} s); the loads there are extrapolated linearly, as OpenSim does",
            stacklevel=2,
        )
    needs_pose = any(
        s.force_expressed_in != "ground" or s.point_expressed_in != "ground"
        for s in inputs.load_series
    )
    R = p = None
    if needs_pose:
        if q is None:
            raise ValueError(
                "`q` is needed: an ExternalForce is expressed in a body, whose pose comes from "
                "forward kinematics at each frame"
            )
        qa = np.asarray(q, dtype=float)
        if qa.shape != (tq.shape[0], skel.nq):
            raise ValueError(
                f"`q` must have shape (nframe, nq) = ({tq.shape[0]}, {skel.nq}), got {qa.shape}"
            )
        R, p = _body_poses(skel, qa)

    def vector(v, frame):
        if frame == "ground":
            return np.asarray(osim_to_world(v))
        b = skel.body_index(frame)
        return np.einsum("nij,nj->ni", R[:, b], v)

    def point(x, frame):
        if frame == "ground":
            return np.asarray(osim_to_world(x))
        b = skel.body_index(frame)
        return p[:, b] + np.einsum("nij,nj->ni", R[:, b], x)

    body, F, P, M = [], [], [], []
    for s in inputs.load_series:
        f = interpolate_like_opensim(lt, s.force, tq)
        x = interpolate_like_opensim(lt, s.point, tq)
        m = interpolate_like_opensim(lt, s.torque, tq)
        body.append(skel.body_index(s.body))
        F.append(vector(f, s.force_expressed_in))
        M.append(vector(m, s.force_expressed_in))
        P.append(point(x, s.point_expressed_in))
    return ExternalLoads(tuple(body), np.stack(F, axis=1), np.stack(P, axis=1), np.stack(M, axis=1))


# ---------------------------------------------------------------------------------------------
# model forces
# ---------------------------------------------------------------------------------------------


def _model_root(path: str) -> ET.Element:
    root = ET.parse(path).getroot()
    model = root.find("Model") if root.tag == "OpenSimDocument" else root
    if model is None:
        raise ValueError(f"'{path}' is not an OpenSim model (no <Model> element)")
    return model


def _applies(elem: ET.Element) -> bool:
    a = elem.findtext("appliesForce")
    if a is not None and a.strip():
        return a.strip().lower() in ("true", "1")
    d = elem.findtext("isDisabled")
    if d is not None and d.strip():
        return d.strip().lower() not in ("true", "1")
    return True


def check_model_forces(model, forces_to_exclude: Sequence[str] = ("Muscles",)) -> list[str]:
    """Refuse a run in which OpenSim's inverse dynamics would include model forces.

    Follows ``DynamicsTool::disableModelForces``: entries are processed in order; ``All``,
    ``Actuators`` and ``Muscles`` are keywords (any case); other entries are group names when
    the ForceSet has groups (OpenSim then does not look at force names) and force names
    otherwise. Forces disabled in the model file do not act.

    Args:
        model: ``(skeleton, info)``; the model file ``info.path`` is read again for its
            ForceSet and ControllerSet.
        forces_to_exclude: the tool's ``forces_to_exclude``.

    Returns:
        Notes for the user (entries that matched nothing, actuators that apply no force).

    Raises:
        ValueError: naming the forces that would act (muscles, passive elements, actuators
            driven by controllers), which jaxbio does not model.
    """
    _, info = _unpack(model)
    root = _model_root(info.path)
    objs = root.find("ForceSet/objects")
    forces = [(o.get("name") or "", o.tag, _applies(o)) for o in (objs if objs is not None else [])]
    groups = {}
    for g in root.findall("ForceSet/groups/ObjectGroup"):
        groups[g.get("name") or ""] = set((g.findtext("members") or "").split())
    ctrl = root.find("ControllerSet/objects")
    n_controllers = len(list(ctrl)) if ctrl is not None else 0
    names = [n for n, _, _ in forces]
    excluded: set[str] = set()
    notes: list[str] = []

    def is_muscle(tag):
        return "Muscle" in tag

    def is_actuator(tag):
        return is_muscle(tag) or tag in _ACTUATOR_TAGS or tag.endswith("Actuator")

    for entry in forces_to_exclude:
        key = entry.upper()
        if key == "ALL":
            excluded = set(names)
            break
        if key == "ACTUATORS":
            excluded |= {n for n, t, _ in forces if is_actuator(t)}
            continue
        if key == "MUSCLES":
            excluded |= {n for n, t, _ in forces if is_muscle(t)}
            continue
        if groups:
            if entry in groups:
                excluded |= groups[entry]
            else:
                extra = (
                    " (it is a force name, but OpenSim looks only for group names in a model "
                    "with force groups, so the force is not excluded)"
                    if entry in names
                    else ""
                )
                notes.append(f"forces_to_exclude entry '{entry}' matches no force group{extra}")
        elif entry in names:
            excluded.add(entry)
        else:
            notes.append(f"forces_to_exclude entry '{entry}' matches no force or group")
    acting = [(n, t) for n, t, a in forces if a and n not in excluded]
    zero = [(n, t) for n, t in acting if t in _ZERO_CONTROL_ACTUATORS and n_controllers == 0]
    bad = [(n, t) for n, t in acting if (n, t) not in zero]
    if zero:
        notes.append(
            f"{len(zero)} actuator(s) stay in the model but apply no force (no controllers): "
            + ", ".join(n for n, _ in zero[:8])
            + (" ..." if len(zero) > 8 else "")
        )
    if bad:
        shown = ", ".join(f"{n} ({t})" for n, t in bad[:10]) + (" ..." if len(bad) > 10 else "")
        raise ValueError(
            f"model '{info.name}': {len(bad)} force(s) would act in OpenSim's inverse dynamics, "
            f"but jaxbio models no force elements: {shown}. Exclude them (forces_to_exclude / "
            "--exclude-forces, e.g. 'Muscles', 'Actuators', 'All' or their names)"
        )
    return notes


def _check_joint_kinds(info: OsimModelInfo) -> None:
    root = _model_root(info.path)
    bad = sorted(
        {
            f"{e.get('name')} ({e.tag})"
            for e in root.iter()
            if e.tag in ("BallJoint", "FreeJoint") and e.get("name") is not None
        }
    )
    if bad:
        raise NotImplementedError(
            f"model '{info.name}' has joints {bad}: OpenSim's inverse-dynamics tool sets their "
            "speeds (angular velocities) to Euler-angle rates, which jaxbio does not reproduce"
        )


# ---------------------------------------------------------------------------------------------
# inverse dynamics over all frames
# ---------------------------------------------------------------------------------------------


class InverseDynamicsTrajectory(eqx.Module):
    """Inverse dynamics of every frame of a trial (leading axis: frames).

    Attributes:
        tau: generalised forces [N m or N] in ``q`` order, (nframe, nv).
        joint_force: force the parent exerts on each body, world frame [N], (nframe, nbody, 3).
        joint_moment: moment the parent exerts on each body about the body origin, world
            frame [N m], (nframe, nbody, 3).
        body_position: world position of each body origin [m], (nframe, nbody, 3).
        body_rotation: body axes in world, (nframe, nbody, 3, 3), or None (computed with
            ``joint_frames=True``).
        joint_centre: world position of the centre of each body's joint (origin of the
            joint's child frame) [m], (nframe, nbody, 3), or None.
    """

    tau: Float[Array, "nframe nv"]
    joint_force: Float[Array, "nframe nbody 3"]
    joint_moment: Float[Array, "nframe nbody 3"]
    body_position: Float[Array, "nframe nbody 3"]
    body_rotation: Float[Array, "nframe nbody 3 3"] | None = None
    joint_centre: Float[Array, "nframe nbody 3"] | None = None

    @property
    def nframe(self) -> int:
        """Number of frames."""
        return int(self.tau.shape[0])


def _joint_centres_in_body(skel: Skeleton) -> Array:
    """Origin of each body's joint child frame (M) in body coordinates, (nbody, 3).

    A hinge chain carries it as its anchor; an OpenSim spatial transform folds in the body's
    pose in M, ``(R_MB, p_MB)``, so ``p_BM = -R_MB^T p_MB``. Slide and jointless bodies: the
    body origin. Traceable (the numbers stay skeleton parameters).
    """
    zero = jnp.zeros(3, skel.body_pos.dtype)
    rows = []
    for js in skel.body_joints:
        row = zero
        for j in js:
            jt = skel.joints[j]
            if isinstance(jt, Hinge):
                row = jnp.asarray(jt.anchor, zero.dtype)
                break
            if isinstance(jt, CustomJoint) and isinstance(jt.params, OsimJointTransform):
                R, p = jt.params.child_rotation, jt.params.child_position
                row = -(R * p[:, None]).sum(0).astype(zero.dtype)
                break
        rows.append(row)
    return jnp.stack(rows) if rows else jnp.zeros((0, 3), zero.dtype)


def _check_trajectory(skel: Skeleton, q, qd, qdd, loads) -> int:
    n = None
    for name, a in (("q", q), ("qd", qd), ("qdd", qdd)):
        shp = tuple(np.shape(a))
        size = skel.nq if name == "q" else skel.nv
        if len(shp) != 2 or shp[1] != size or (n is not None and shp[0] != n):
            rows = "nframe" if n is None else str(n)
            raise ValueError(f"`{name}` must have shape ({rows}, {size}), got {shp}")
        n = shp[0]
    if loads is not None:
        if not isinstance(loads, ExternalLoads):
            raise TypeError(f"`loads` must be jaxbio.ExternalLoads or None, got {type(loads)}")
        if loads.force.ndim != 3 or loads.force.shape[0] != n:
            raise ValueError(
                f"`loads` must hold one set of loads per frame (force of shape ({n}, nload, 3)), "
                f"got {tuple(loads.force.shape)}"
            )
    return int(n)


def compile_inverse_dynamics(
    model,
    q,
    qd,
    qdd,
    loads: ExternalLoads | None = None,
    *,
    joint_frames: bool = False,
    fast_compile: bool = True,
    timings: dict | None = None,
) -> Callable[..., InverseDynamicsTrajectory]:
    """Compile inverse dynamics over all frames: one jitted, vmapped program.

    The skeleton's numbers are arguments of the program: a model with the same structure and
    other numbers, or the same shapes again, reuses the compiled program (kept in a small
    in-process cache; ``timings`` then reports zeros). With ``fast_compile`` (the default)
    XLA compiles at LLVM optimisation level 0 with its classic CPU fusion emitters (module
    constant ``_FAST_COMPILE``): about three times faster, the same numbers to rounding.

    Args:
        model: ``(skeleton, info)``.
        q: coordinates (nframe, nq); with ``qd`` and ``qdd``, the shapes and dtypes the
            program is built for.
        qd: speeds (nframe, nv).
        qdd: accelerations (nframe, nv).
        loads: per-frame loads (leading axis nframe) or None.
        joint_frames: also compute body rotations and joint centres (for joint reactions).
        fast_compile: compile with ``_FAST_COMPILE`` rather than XLA's defaults.
        timings: if a dict, receives ``trace`` (tracing and lowering) and ``xla`` (XLA
            compilation) in seconds.

    Returns:
        ``fn(q, qd, qdd, loads) -> InverseDynamicsTrajectory``.
    """
    skel, _ = _unpack(model)
    _check_trajectory(skel, q, qd, qdd, loads)
    params, static = eqx.partition(skel, eqx.is_array)
    args = (params, jnp.asarray(q), jnp.asarray(qd), jnp.asarray(qdd), loads)
    leaves, treedef = jax.tree_util.tree_flatten(args)
    key = (
        jax.tree_util.tree_structure(skel),
        tuple(x for x in jax.tree_util.tree_leaves(static)),
        treedef,
        tuple((x.shape, x.dtype) for x in leaves),
        bool(joint_frames),
        bool(fast_compile),
    )
    t0 = time.perf_counter()
    compiled = _COMPILED.get(key)
    t1 = t0
    if compiled is None:
        batched = jax.jit(jax.vmap(partial(_one_frame, static, joint_frames), (None, 0, 0, 0, 0)))
        lowered = batched.lower(*args)
        t1 = time.perf_counter()
        compiled = _compile(lowered, _FAST_COMPILE if fast_compile else ())
        while len(_COMPILED) >= _CACHE_SIZE:
            _COMPILED.pop(next(iter(_COMPILED)))
        _COMPILED[key] = compiled
    if timings is not None:
        timings["trace"] = t1 - t0
        timings["xla"] = time.perf_counter() - t1

    def run(q, qd, qdd, loads=None):
        return compiled(params, jnp.asarray(q), jnp.asarray(qd), jnp.asarray(qdd), loads)

    return run


# compiled programs by static structure, shapes and options (a skeleton with other numbers
# but the same structure reuses them: its numbers are arguments)
_COMPILED: dict = {}
_CACHE_SIZE = 16


# compile with the first option set this XLA accepts (default options last)
_compile = compile_first_accepted


def _one_frame(static, joint_frames, params, q, qd, qdd, loads):
    skel = eqx.combine(params, static)
    r = inverse_dynamics(skel, q, qd, qdd, loads)
    rot = centre = None
    if joint_frames:
        kin = forward_kinematics(skel, q)
        rot = kin.rotation
        c = _joint_centres_in_body(skel).astype(rot.dtype)
        centre = kin.position + jnp.einsum("bij,bj->bi", rot, c)
    return InverseDynamicsTrajectory(
        r.tau, r.joint_force, r.joint_moment, r.body_position, rot, centre
    )


def _check_finite_result(res: InverseDynamicsTrajectory, info: OsimModelInfo, times=None):
    tau = np.asarray(res.tau)
    if np.all(np.isfinite(tau)):
        return
    k, i = np.argwhere(~np.isfinite(tau))[0]
    when = f" (t = {times[k]:g} s)" if times is not None else ""
    raise ValueError(
        f"inverse dynamics produced NaN or inf at frame {k}{when}, coordinate "
        f"'{info.coordinates[i].name}'; check the inputs of that frame"
    )


def run_inverse_dynamics(
    model,
    q,
    qd,
    qdd,
    loads: ExternalLoads | None = None,
    *,
    joint_frames: bool = False,
    fast_compile: bool = True,
) -> InverseDynamicsTrajectory:
    """Generalised forces and joint reactions of every frame, in one jitted, vmapped call.

    :func:`jaxbio.dynamics.inverse_dynamics` (recursive Newton-Euler, Featherstone 2008)
    with the model's gravity, mapped over the leading (frame) axis.

    Args:
        model: ``(skeleton, info)``.
        q: coordinates (nframe, nq) [rad or m].
        qd: speeds (nframe, nv) [rad/s or m/s].
        qdd: accelerations (nframe, nv) [rad/s^2 or m/s^2].
        loads: from :func:`external_loads`, or None.
        joint_frames: also return body rotations and joint centres (for
            :func:`joint_reactions`).
        fast_compile: see :func:`compile_inverse_dynamics`.

    Returns:
        :class:`InverseDynamicsTrajectory`.

    Raises:
        ValueError: on shapes that do not match the model, or NaN in the result.
    """
    skel, info = _unpack(model)
    if not jax.config.jax_enable_x64:
        warnings.warn(
            "jax_enable_x64 is off: inverse dynamics runs in float32 (about 1e-4 relative "
            "error against OpenSim); enable it with jax.config.update('jax_enable_x64', True)",
            stacklevel=2,
        )
    fn = compile_inverse_dynamics(
        model, q, qd, qdd, loads, joint_frames=joint_frames, fast_compile=fast_compile
    )
    res = fn(q, qd, qdd, loads)
    _check_finite_result(res, info)
    return res


# ---------------------------------------------------------------------------------------------
# output
# ---------------------------------------------------------------------------------------------


def generalized_force_labels(model) -> tuple[tuple[str, ...], tuple[int, ...]]:
    """OpenSim's inverse-dynamics column labels and the ``tau`` index of each.

    ``<coordinate>_moment`` for rotational coordinates, ``<coordinate>_force`` for
    translational and coupled ones, in OpenSim's multibody (mobility) order.
    """
    _, info = _unpack(model)
    order = info.mobility_order
    labels = tuple(
        info.coordinates[i].name
        + ("_moment" if info.coordinates[i].motion_type == "rotational" else "_force")
        for i in order
    )
    return labels, tuple(order)


def _check_times(times, n: int) -> np.ndarray:
    t = np.asarray(times, dtype=float)
    if t.shape != (n,):
        raise ValueError(f"`times` must have shape (nframe,) = ({n},), got {t.shape}")
    return t


def write_id_sto(
    path: str | os.PathLike,
    result: InverseDynamicsTrajectory,
    model,
    times,
    *,
    precision: int = 12,
) -> Path:
    """Write generalised forces as OpenSim's inverse-dynamics ``.sto`` (atomically).

    Args:
        path: target file (its folder must exist).
        result: from :func:`run_inverse_dynamics`.
        model: ``(skeleton, info)``.
        times: frame times [s], (nframe,).
        precision: significant digits.

    Returns:
        The path written.
    """
    labels, idx = generalized_force_labels(model)
    t = _check_times(times, result.nframe)
    data = np.asarray(result.tau)[:, list(idx)]
    return write_sto(
        path, t, labels, data, False, "Inverse Dynamics Generalized Forces", precision=precision
    )


def _joint_names(skel: Skeleton, info: OsimModelInfo) -> list[str]:
    """OpenSim name of the joint whose child is each body."""
    names: list[str | None] = [None] * skel.nbody
    q_sl = skel.q_slices
    for c in info.coordinates:
        for j, (s, n) in enumerate(q_sl):
            if s <= c.index < s + n:
                names[skel.joint_body[j]] = c.joint
                break
    if any(n is None for n in names):
        found = _weld_joint_names(info.path, skel.body_names)
        names = [n if n is not None else found.get(b, f"{b}_joint") for n, b in
                 zip(names, skel.body_names, strict=True)]  # fmt: skip
    return [str(n) for n in names]


def _weld_joint_names(path: str, bodies: Sequence[str]) -> dict[str, str]:
    """Child body -> joint name from the model file (for joints without coordinates)."""
    model = _model_root(path)
    out: dict[str, str] = {}
    bodyset = set(bodies)
    for b in model.findall("BodySet/objects/Body"):  # 3.x: the joint lives in its child body
        for j in b.findall("Joint/*"):
            if j.get("name") and b.get("name") in bodyset:
                out[b.get("name")] = j.get("name")
    for j in model.findall("JointSet/objects/*"):
        ref = (j.findtext("socket_child_frame") or j.findtext("child_frame") or "").strip()
        name = ref.rstrip("/").rpartition("/")[2]
        if name not in bodyset:
            for f in j.findall("frames/PhysicalOffsetFrame"):
                if f.get("name") == name:
                    name = (f.findtext("socket_parent") or "").strip().rpartition("/")[2]
        if name in bodyset and j.get("name"):
            out[name] = j.get("name")
    return out


def joint_reactions(
    result: InverseDynamicsTrajectory, model, frame: str = "ground"
) -> tuple[tuple[str, ...], np.ndarray]:
    """Joint reaction loads on the child bodies, as columns like OpenSim's JointReaction.

    For each body (in skeleton order) and its OpenSim joint: the force and moment the parent
    exerts on the body across the joint, the moment about the joint centre (origin of the
    joint's child frame), and the joint centre's position, all in ``frame``: ``"ground"``
    (OpenSim ground axes, y up; position from the ground origin), ``"child"`` (the child body
    frame; position from its origin) or ``"parent"`` (the parent body frame, ground for a
    body on ground).

    Args:
        result: from :func:`run_inverse_dynamics` with ``joint_frames=True``.
        model: ``(skeleton, info)``.
        frame: ``"ground"``, ``"parent"`` or ``"child"``.

    Returns:
        ``(labels, data)``: ``<joint>_on_<body>_in_<frame name>_{fx,fy,fz,mx,my,mz,px,py,pz}``
        and the values (nframe, 9 nbody) [N, N m, m].

    Raises:
        ValueError: on an unknown frame or a result computed without joint frames.
    """
    skel, info = _unpack(model)
    if frame not in REACTION_FRAMES:
        raise ValueError(f"`frame` must be one of {list(REACTION_FRAMES)}, got {frame!r}")
    if result.body_rotation is None or result.joint_centre is None:
        raise ValueError(
            "`result` has no body rotations; run run_inverse_dynamics(..., joint_frames=True)"
        )
    F = np.asarray(result.joint_force)
    R = np.asarray(result.body_rotation)
    p = np.asarray(result.body_position)
    c = np.asarray(result.joint_centre)
    # moment about the joint centre: M_c = M_o + (p_o - c) x F
    M = np.asarray(result.joint_moment) + np.cross(p - c, F)
    joints = _joint_names(skel, info)
    labels: list[str] = []
    cols: list[np.ndarray] = []
    for b, body in enumerate(skel.body_names):
        a = -1 if frame == "ground" else (b if frame == "child" else skel.parent[b])
        if a < 0:
            ref = "ground"
            f_, m_, x_ = (world_to_osim(v) for v in (F[:, b], M[:, b], c[:, b]))
        else:
            ref = skel.body_names[a]
            Rt = np.swapaxes(R[:, a], 1, 2)
            f_ = np.einsum("nij,nj->ni", Rt, F[:, b])
            m_ = np.einsum("nij,nj->ni", Rt, M[:, b])
            x_ = np.einsum("nij,nj->ni", Rt, c[:, b] - p[:, a])
        root = f"{joints[b]}_on_{body}_in_{ref}"
        labels += [f"{root}_{s}" for s in ("fx", "fy", "fz", "mx", "my", "mz", "px", "py", "pz")]
        cols += [np.asarray(f_), np.asarray(m_), np.asarray(x_)]
    return tuple(labels), np.concatenate(cols, axis=1)


def write_joint_reactions(
    path: str | os.PathLike,
    result: InverseDynamicsTrajectory,
    model,
    times,
    *,
    frame: str = "ground",
    precision: int = 12,
) -> Path:
    """Write :func:`joint_reactions` as an OpenSim ``.sto`` (atomically).

    Args:
        path: target file (its folder must exist).
        result: from :func:`run_inverse_dynamics` with ``joint_frames=True``.
        model: ``(skeleton, info)``.
        times: frame times [s], (nframe,).
        frame: ``"ground"``, ``"parent"`` or ``"child"``.
        precision: significant digits.

    Returns:
        The path written.
    """
    labels, data = joint_reactions(result, model, frame)
    t = _check_times(times, result.nframe)
    return write_sto(path, t, labels, data, False, "Joint Reaction Loads", precision=precision)


# ---------------------------------------------------------------------------------------------
# the tool: setup file or settings -> files
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class IDSettings:
    """Settings of one inverse-dynamics run (an OpenSim ID setup, or flags).

    Attributes:
        model_file: the ``.osim`` model.
        coordinates_file: the coordinates (``.mot``/``.sto``).
        external_loads_file: ExternalLoads XML, or None.
        cutoff_hz: coordinate low-pass cutoff [Hz], None for no filtering.
        time_range: (start, end) [s].
        forces_to_exclude: as OpenSim's (default: muscles).
        output_file: the generalised-force ``.sto``.
        joint_reactions_file: where to write joint reactions, or None.
        reaction_frame: ``"ground"``, ``"parent"`` or ``"child"``.
        method: ``"opensim"`` or ``"butterworth_fd"`` (see :func:`preprocess`).
        fast_compile: see :func:`compile_inverse_dynamics`.
        notes: settings of a setup file that are not reproduced.
    """

    model_file: Path
    coordinates_file: Path
    external_loads_file: Path | None = None
    cutoff_hz: float | None = None
    time_range: tuple[float, float] = (-math.inf, math.inf)
    forces_to_exclude: tuple[str, ...] = ("Muscles",)
    output_file: Path = Path("inverse_dynamics.sto")
    joint_reactions_file: Path | None = None
    reaction_frame: str = "ground"
    method: str = "opensim"
    fast_compile: bool = True
    notes: tuple[str, ...] = field(default=())

    def __post_init__(self):
        if self.reaction_frame not in REACTION_FRAMES:
            raise ValueError(
                f"`reaction_frame` must be one of {list(REACTION_FRAMES)}, got "
                f"{self.reaction_frame!r}"
            )
        if self.method not in ("opensim", "butterworth_fd"):
            raise ValueError(f"`method` must be 'opensim' or 'butterworth_fd', got {self.method!r}")


def settings_from_setup(path: str | os.PathLike, **overrides) -> IDSettings:
    """Settings of an OpenSim ``InverseDynamicsTool`` setup file, with overrides.

    File names are resolved against the setup's folder (as OpenSim does); the output goes to
    ``results_directory/output_gen_force_file``.

    Args:
        path: the setup XML.
        **overrides: :class:`IDSettings` fields that replace the setup's (None values are
            ignored).

    Returns:
        :class:`IDSettings`; ``notes`` lists setup entries that are not reproduced.

    Raises:
        FileNotFoundError, ValueError: from :func:`jaxbio.io.opensim_setup.read_id_setup`, or
            when the setup names no model or coordinates and no override gives them.
    """
    s = read_id_setup(path)
    notes = []
    if s.joints_to_report_body_forces:
        notes.append(
            f"joints_to_report_body_forces {list(s.joints_to_report_body_forces)}: OpenSim's "
            f"'equivalent body forces' file ({s.output_body_forces_file}) is not produced; use "
            "--joint-reactions for joint reaction loads"
        )
    if s.coordinates_in_degrees is not None:
        notes.append(
            "coordinates_in_degrees is ignored (as by OpenSim 4: the coordinates file's "
            "inDegrees header decides)"
        )
    model_file = s.model_file
    if model_file is not None and not model_file.is_file():
        # OpenSim 4.6 opens the model before it changes to the setup's folder, so a relative
        # model_file is found from the current folder; accept that too, and say so
        raw = _raw_setting(s.setup_file, "model_file")
        if raw and not Path(raw).is_absolute() and Path(raw).is_file():
            notes.append(
                f"model_file '{raw}' is not beside the setup ({model_file}); using "
                f"'{Path(raw).resolve()}' from the current folder, as OpenSim does"
            )
            model_file = Path(raw).resolve()
    base = dict(
        model_file=model_file,
        coordinates_file=s.coordinates_file,
        external_loads_file=s.external_loads_file,
        cutoff_hz=s.coordinates_cutoff_hz,
        time_range=s.time_range,
        forces_to_exclude=tuple(s.forces_to_exclude),
        output_file=s.output_gen_force_path,
        notes=tuple(notes),
    )
    base.update({k: v for k, v in overrides.items() if v is not None})
    for key in ("model_file", "coordinates_file"):
        if base.get(key) is None:
            raise ValueError(f"{s.setup_file}: the setup names no {key} and none was given")
    return IDSettings(**base)


def _raw_setting(path: Path, tag: str) -> str | None:
    root = ET.parse(path).getroot()
    elem = root.find(f".//InverseDynamicsTool/{tag}")
    if elem is None:
        elem = root.find(f"./{tag}")
    return None if elem is None or not (elem.text or "").strip() else elem.text.strip()


@dataclass(frozen=True)
class IDRun:
    """What :func:`run_id_tool` did.

    Attributes:
        settings: the settings run.
        timings: seconds per stage: ``parse``, ``preprocess``, ``compile`` (tracing and XLA
            compilation), ``compute`` (the first call of the compiled program), ``write``.
        times: frame times [s], (nframe,).
        result: the :class:`InverseDynamicsTrajectory`.
        written: the files written.
    """

    settings: IDSettings
    timings: dict
    times: np.ndarray
    result: InverseDynamicsTrajectory
    written: tuple[Path, ...]


def run_id_tool(
    settings: IDSettings,
    progress: Callable[[str], None] | None = None,
    *,
    create_folders: bool = False,
) -> IDRun:
    """Run inverse dynamics end to end: read, pre-process, compute, write.

    Args:
        settings: :class:`IDSettings` (e.g. from :func:`settings_from_setup`).
        progress: called with one line per stage (e.g. ``print``), or None.
        create_folders: create missing output folders before writing (OpenSim creates its
            results directory); otherwise a missing folder is an error.

    Returns:
        :class:`IDRun` with the stage timings.

    Raises:
        FileNotFoundError, ValueError, NotImplementedError: from the stages; messages name
            the file, column, body or force concerned.
    """
    say = progress or (lambda msg: None)
    st = settings
    timings: dict[str, float] = {}
    for note in st.notes:
        warnings.warn(note, stacklevel=2)

    t0 = time.perf_counter()
    if not Path(st.model_file).is_file():
        raise FileNotFoundError(f"model file not found: '{st.model_file}'")
    model = load_osim_with_info(st.model_file)
    skel, info = model
    for note in check_model_forces(model, st.forces_to_exclude):
        warnings.warn(note, stacklevel=2)
    inputs = load_id_inputs(model, st.coordinates_file, st.external_loads_file)
    timings["parse"] = time.perf_counter() - t0
    nload = len(inputs.load_series)
    say(
        f"parse: model '{info.name}' ({skel.nbody} bodies, {skel.nq} coordinates), "
        f"{inputs.time.shape[0]} coordinate rows, {nload} external force(s) "
        f"[{timings['parse']:.2f} s]"
    )

    t0 = time.perf_counter()
    q, qd, qdd, times = preprocess(model, inputs, st.cutoff_hz, st.time_range, method=st.method)
    loads = external_loads(model, inputs, times, q)
    timings["preprocess"] = time.perf_counter() - t0
    filt = "no filter" if st.cutoff_hz is None or st.cutoff_hz < 0 else f"{st.cutoff_hz:g} Hz"
    say(
        f"preprocess ({st.method}, {filt}): {times.shape[0]} frames, {times[0]:.6g} to "
        f"{times[-1]:.6g} s [{timings['preprocess']:.2f} s]"
    )

    frames = st.joint_reactions_file is not None
    t0 = time.perf_counter()
    split: dict[str, float] = {}
    fn = compile_inverse_dynamics(
        model, q, qd, qdd, loads, joint_frames=frames, fast_compile=st.fast_compile, timings=split
    )
    timings["compile"] = time.perf_counter() - t0
    say(
        f"compile: one vmapped program for {times.shape[0]} frames [{timings['compile']:.2f} s: "
        f"trace {split['trace']:.2f} s, XLA {split['xla']:.2f} s]"
    )

    t0 = time.perf_counter()
    result = fn(q, qd, qdd, loads)
    jax.block_until_ready(result)
    timings["compute"] = time.perf_counter() - t0
    _check_finite_result(result, info, times)
    say(
        f"compute: {times.shape[0]} frames [{timings['compute']:.3f} s, "
        f"{1e6 * timings['compute'] / times.shape[0]:.1f} us/frame]"
    )

    t0 = time.perf_counter()
    outputs = [st.output_file] + ([st.joint_reactions_file] if st.joint_reactions_file else [])
    for folder in {Path(p).parent for p in outputs}:
        if create_folders and str(folder) and not folder.is_dir():
            folder.mkdir(parents=True)
            say(f"created output folder {folder}")
    written = [write_id_sto(st.output_file, result, model, times)]
    if st.joint_reactions_file is not None:
        written.append(
            write_joint_reactions(
                st.joint_reactions_file, result, model, times, frame=st.reaction_frame
            )
        )
    timings["write"] = time.perf_counter() - t0
    say("write: " + ", ".join(str(p) for p in written) + f" [{timings['write']:.2f} s]")
    return IDRun(settings=st, timings=timings, times=times, result=result, written=tuple(written))
