"""OpenSim inverse kinematics and scaling tools: setup file in, OpenSim files out.

``jaxbio ik --setup Setup_IK.xml`` and ``jaxbio scale --setup Setup_Scale.xml`` run OpenSim
tool setups unchanged: file names in the setup are relative to the setup file's folder (as
OpenSim resolves them), and command-line flags override them (relative to the current
folder). The same is available from Python as :func:`run_ik_setup` and
:func:`run_scale_setup`.

What the IK tool does, following OpenSim's ``InverseKinematicsTool``:

- markers: the applied ``IKMarkerTask`` s give the weights; only markers in that set are
  tracked (all markers of the file with weight 1 if the set has no marker task); markers the
  model lacks are ignored, missing samples (NaN) drop out of that frame;
- coordinates: applied ``IKCoordinateTask`` s pull a coordinate towards its default value, a
  manual value, or the column of ``coordinate_file`` (interpolated linearly at the marker
  times); clamped coordinates are kept in their range, locked ones at their default value;
  enforced ``CoordinateCouplerConstraint`` s are satisfied exactly (``constraint_weight``
  Inf);
- frames: the marker rows nearest to the ``time_range`` ends, solved in order, each from the
  previous solution (frame 0 from the model's default pose);
- output: a ``.mot`` in OpenSim's coordinate order with rotational coordinates in degrees
  (``inDegrees=yes``), and with ``report_errors`` the ``<name>_ik_marker_errors.sto`` table
  (total squared error, RMS and maximum marker error per frame, as OpenSim computes them:
  the RMS divides by the number of markers in use, a missing one counting as zero error),
  and with ``report_marker_locations`` the ``<name>_ik_model_marker_locations.sto`` table
  (each model marker in use at the solution, ``<marker>_tx/_ty/_tz`` in the ground frame).

The solver converges to a step tolerance (``--tol``, 1e-6 rad or m by default), which is much
tighter than what OpenSim's ``accuracy`` of 1e-4 or 1e-5 achieves; the minimised objective is
OpenSim's, so the result is OpenSim's solution run to convergence.
"""

import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

__all__ = ["IKToolResult", "ScaleToolResult", "add_parser", "run_ik_setup", "run_scale_setup"]


class _Say:
    """Progress lines ``[  t s] message`` on stderr (stdout keeps the summary)."""

    def __init__(self, quiet: bool = False, stream=None):
        self.quiet = quiet
        self.stream = stream
        self.t0 = time.perf_counter()

    def __call__(self, msg: str) -> None:
        if not self.quiet:
            out = self.stream or sys.stderr
            print(f"[{time.perf_counter() - self.t0:6.1f} s] {msg}", file=out, flush=True)


def _quiet(msg: str) -> None:
    return None


@dataclass
class IKToolResult:
    """What :func:`run_ik_setup` computed and wrote.

    Attributes:
        time: times of the solved frames [s], (nframe,).
        coordinate_names: model coordinates in ``q`` order.
        q: solution in ``q`` order, radians and metres, (nframe, nq).
        result: the :class:`jaxbio.inverse_kinematics.IKResult` (errors over weighted markers).
        total_squared_error, marker_error_rms, marker_error_max: OpenSim's per-frame marker
            error report (over the markers in use, a missing marker counting as zero).
        markers_in_use: names of the tracked markers.
        files: paths written.
        solve_seconds: wall time of the solve (compilation included).
        coordinate_sd: standard deviation of every coordinate for independent marker noise
            of ``marker_noise`` per axis, first order at the solution, in ``q`` order,
            radians and metres, (nframe, nq); 0 for locked and coupled coordinates (see
            :func:`jaxbio.inverse_kinematics.coordinate_uncertainty`).
    """

    time: np.ndarray
    coordinate_names: tuple[str, ...]
    q: np.ndarray
    result: object
    total_squared_error: np.ndarray
    marker_error_rms: np.ndarray
    marker_error_max: np.ndarray
    markers_in_use: tuple[str, ...]
    files: list[Path] = field(default_factory=list)
    solve_seconds: float = 0.0
    coordinate_sd: np.ndarray | None = None


def _need_file(path, what: str) -> Path:
    if path is None:
        raise ValueError(f"{what}: no file given (the setup leaves it empty or 'Unassigned')")
    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"{what}: no such file: {p}")
    return p


def _frame_range(times: np.ndarray, time_range) -> np.ndarray:
    """Row indices OpenSim solves: nearest rows to the time range clipped to the data."""
    t0 = max(float(times[0]), float(time_range[0]))
    t1 = min(float(times[-1]), float(time_range[1]))
    if t1 < t0:
        raise ValueError(f"time_range {tuple(time_range)} does not overlap the marker data "
                         f"({times[0]:g} to {times[-1]:g} s)")  # fmt: skip
    i0 = int(np.argmin(np.abs(times - t0)))
    i1 = int(np.argmin(np.abs(times - t1)))
    return np.arange(i0, i1 + 1)


def coordinate_table(tasks, path, what: str = "coordinate_file"):
    """The coordinates that ``from_file`` coordinate tasks track (a ``Table``), or None.

    Raises:
        FileNotFoundError: such a task exists and ``path`` (named ``what``) does not.
    """
    from .io.opensim_files import read_table

    if not any(t.kind == "coordinate" and t.apply and t.value_type == "from_file" for t in tasks):
        return None
    return read_table(_need_file(path, what))


def write_coordinates(path, info, time_, q, name: str = "Coordinates") -> Path:
    """Write ``q`` (nframe, nq; jaxbio order, radians) as OpenSim writes an IK ``.mot``.

    Columns in the model's coordinate order, rotational ones in degrees (``inDegrees=yes``).
    """
    from .io.opensim_files import Table, coordinates_to_degrees, write_mot

    order = list(info.osim_order)
    labels = tuple(info.coordinate_names[i] for i in order)
    kinds = {c.name: c.motion_type for c in info.coordinates}
    table = coordinates_to_degrees(
        Table(labels=labels, data=np.asarray(q)[:, order], time=np.asarray(time_)), kinds
    )
    return write_mot(path, table.time, table.labels, table.data, in_degrees=True, name=name)


def solve_ik_problem(skel, prob: dict, **kwargs):
    """:func:`jaxbio.inverse_kinematics` on the arrays of :func:`ik_problem`.

    ``kwargs`` (``tol``, ``max_iter``, ``progress``...) are passed on.
    """
    import jax.numpy as jnp

    from .inverse_kinematics import inverse_kinematics

    return inverse_kinematics(
        skel,
        jnp.asarray(prob["targets"], skel.marker_pos.dtype),
        prob["weights"],
        coordinate_tasks=prob["coordinate_tasks"],
        q0=prob["q0"],
        lower=prob["lower"],
        upper=prob["upper"],
        locked=prob["locked"],
        expand=prob["expand"],
        **kwargs,
    )


def ik_problem(skel, info, trial, tasks, coordinate_table=None, *, rows=None):
    """Arrays of the OpenSim IK problem for a model, a marker trial and an IK task set.

    Args:
        skel: the model, from :func:`jaxbio.io.opensim.load_osim_with_info`.
        info: its :class:`jaxbio.io.opensim.OsimModelInfo`.
        trial: marker :class:`jaxbio.trials.Trial` in OpenSim's ground frame (as read).
        tasks: :class:`jaxbio.io.opensim_setup.IKTask` sequence.
        coordinate_table: coordinates for ``from_file`` tasks (a ``Table``), optional.
        rows: trial rows to use (default: all).

    Returns:
        dict with ``targets`` (nframe, nmarker, 3) in jaxbio's world frame, ``weights``
        (nmarker,), ``in_use`` (nmarker,) bool, ``coordinate_tasks`` (value, weight) or None,
        ``lower``, ``upper``, ``locked``, ``q0``, ``expand`` and ``time``.
    """
    import jax
    import jax.numpy as jnp

    from .io.opensim import expand_coupled, osim_to_world
    from .io.opensim_files import coordinates_to_radians

    rows = np.arange(trial.nframe) if rows is None else np.asarray(rows)
    markers = np.asarray(osim_to_world(jnp.asarray(trial.markers[rows])))
    nq = skel.nq
    marker_tasks = {t.name: t.weight for t in tasks if t.kind == "marker" and t.apply}
    if not marker_tasks:
        marker_tasks = dict.fromkeys(trial.marker_names, 1.0)
    targets = np.full((len(rows), len(skel.marker_names), 3), np.nan)
    weights = np.zeros(len(skel.marker_names))
    in_use = np.zeros(len(skel.marker_names), bool)
    for i, name in enumerate(trial.marker_names):
        if name in marker_tasks and name in skel.marker_names:
            k = skel.marker_index(name)
            targets[:, k] = markers[:, i]
            weights[k] = marker_tasks[name]
            in_use[k] = True
    if not in_use.any():
        raise ValueError(
            "no marker of the trial is both in the IK task set and on the model: trial "
            f"markers {list(trial.marker_names)[:8]}..., model markers "
            f"{list(skel.marker_names)[:8]}..."
        )
    coords = {c.name: c for c in info.coordinates}
    locked = np.array([c.locked for c in info.coordinates], bool)
    dependent = list(info.dependent_indices)
    locked_solver = locked.copy()
    locked_solver[dependent] = True
    q_range = np.asarray(info.q_range)
    clamped = np.array([c.clamped for c in info.coordinates], bool)
    lower = np.where(clamped & ~locked_solver, q_range[:, 0], -np.inf)
    upper = np.where(clamped & ~locked_solver, q_range[:, 1], np.inf)
    default_q = np.asarray(info.default_q, float)
    expand = jax.tree_util.Partial(expand_coupled, info) if dependent else None
    q0 = np.asarray(expand(jnp.asarray(default_q))) if expand is not None else default_q

    cvalue = np.zeros((len(rows), nq))
    cweight = np.zeros(nq)
    any_task = False
    times = np.asarray(trial.time)[rows]
    table = None
    for t in tasks:
        if t.kind != "coordinate" or not t.apply:
            continue
        if t.name not in coords:
            raise ValueError(f"IKCoordinateTask '{t.name}': the model has no such coordinate")
        j = coords[t.name].index
        if locked_solver[j] or t.weight <= 0:
            continue  # OpenSim drops tasks of locked coordinates
        if t.value_type == "default_value":
            cvalue[:, j] = default_q[j]
        elif t.value_type == "manual_value":
            cvalue[:, j] = float(t.value)
        else:
            if coordinate_table is None:
                raise ValueError(
                    f"IKCoordinateTask '{t.name}' takes its values from_file but no "
                    "coordinate_file is given"
                )
            if table is None:
                kinds = {c.name: c.motion_type for c in info.coordinates}
                table = coordinates_to_radians(coordinate_table, kinds)
            cvalue[:, j] = np.interp(times, table.time, table.column(t.name))
        cweight[j] = t.weight
        any_task = True
    return dict(
        targets=targets,
        weights=weights,
        in_use=in_use,
        coordinate_tasks=(cvalue, cweight) if any_task else None,
        lower=lower,
        upper=upper,
        locked=locked_solver,
        q0=q0,
        expand=expand,
        time=times,
    )


def opensim_marker_report(errors: np.ndarray, in_use: np.ndarray):
    """OpenSim's marker error columns from per-marker distances (NaN where missing).

    ``total_squared_error`` sums the squared distances of the markers in use,
    ``marker_error_RMS = sqrt(total / n_in_use)`` (a missing marker counts as zero error,
    as Simbody's ``Markers`` reports it) and ``marker_error_max`` is the largest distance.
    """
    e = np.where(np.isfinite(errors), errors, 0.0)[:, in_use]
    total = (e * e).sum(1)
    n = int(in_use.sum())
    return total, np.sqrt(total / max(n, 1)), e.max(1, initial=0.0)


def run_ik_setup(
    setup,
    *,
    model=None,
    markers=None,
    out=None,
    results_dir=None,
    tol: float = 1e-6,
    max_iter: int = 30,
    chunk_size: int = 256,
    progress=None,
    marker_noise: float = 1e-3,
) -> IKToolResult:
    """Run an OpenSim ``InverseKinematicsTool`` setup file with jaxbio's solver.

    Args:
        setup: the setup XML.
        model: ``.osim`` file replacing the setup's ``model_file``.
        markers: ``.trc`` file replacing the setup's ``marker_file``.
        out: ``.mot`` file replacing the setup's ``output_motion_file``.
        results_dir: folder of the marker-error table (default: the folder of ``out`` when it
            is given, else the setup's ``results_directory``).
        tol: convergence tolerance of the solver on the largest step [rad or m].
        max_iter: iteration budget per frame (the first frame gets four times as many).
        chunk_size: frames per compiled block (progress is reported after each).
        progress: callable taking a message string (default: silent).
        marker_noise: marker noise [m] per axis behind ``coordinate_sd`` (default 1 mm). With
            ``report_errors`` the setup also writes ``<name>_ik_coordinate_sd.sto``: how far
            that much noise moves each coordinate (degrees or metres, per frame).

    Returns:
        :class:`IKToolResult`.

    Raises:
        FileNotFoundError: a file named by the setup or the arguments does not exist.
        ValueError: the setup and the files do not fit together (the message says how).
        NotImplementedError: finite ``constraint_weight`` with coupled coordinates.
    """
    import jax.numpy as jnp

    from .io.opensim import load_osim_with_info
    from .io.opensim_files import (
        Table,
        coordinates_to_degrees,
        read_trc,
        write_sto,
    )
    from .io.opensim_setup import read_ik_setup

    say = progress or _quiet
    st = read_ik_setup(_need_file(setup, "`setup`"))
    model_file = _need_file(model if model is not None else st.model_file, "model file")
    marker_file = _need_file(markers if markers is not None else st.marker_file, "marker file")
    out_file = Path(out) if out is not None else st.output_motion_file
    if results_dir is not None:
        res_dir = Path(results_dir)
    elif out is not None:
        res_dir = Path(out).resolve().parent
    else:
        res_dir = st.results_directory
    skel, info = load_osim_with_info(model_file)
    say(f"model {model_file.name}: {skel.nbody} bodies, {skel.nq} coordinates, "
        f"{len(skel.marker_names)} markers")  # fmt: skip
    if info.dependent_indices and not math.isinf(st.constraint_weight):
        raise NotImplementedError(
            f"constraint_weight = {st.constraint_weight} (a soft constraint) with coupled "
            "coordinates is not supported; jaxbio enforces coordinate couplers exactly "
            "(constraint_weight Inf)"
        )
    trial = read_trc(marker_file)
    rows = _frame_range(np.asarray(trial.time), st.time_range)
    ctable = coordinate_table(st.tasks, st.coordinate_file)
    prob = ik_problem(skel, info, trial, st.tasks, ctable, rows=rows)
    in_use = prob["in_use"]
    unused = [n for n in st.marker_weights if n not in trial.marker_names]
    say(f"markers {marker_file.name}: {len(rows)} frames ({prob['time'][0]:g} to "
        f"{prob['time'][-1]:g} s), {int(in_use.sum())} tracked"
        + (f"; tasks without data: {unused}" if unused else ""))  # fmt: skip
    t0 = time.perf_counter()

    def block_done(done, total):
        el = time.perf_counter() - t0
        say(f"solved {done}/{total} frames ({el:.1f} s, compilation included)")

    res = solve_ik_problem(
        skel,
        prob,
        tol=tol,
        max_iter=max_iter,
        chunk_size=chunk_size,
        progress=block_done,
        marker_noise=marker_noise,
    )
    q = np.asarray(res.q)
    elapsed = time.perf_counter() - t0
    errors = np.asarray(res.marker_error)
    zero_weight = in_use & (prob["weights"] <= 0)
    if zero_weight.any():
        from .inverse_kinematics import marker_errors

        for t in range(q.shape[0]):
            d, _, _ = marker_errors(skel, jnp.asarray(q[t]), jnp.asarray(prob["targets"][t]))
            errors[t, zero_weight] = np.asarray(d)[zero_weight]
    total, rms, mx = opensim_marker_report(errors, in_use)
    nconv = int(np.asarray(res.converged).sum())
    say(f"IK done in {elapsed:.1f} s ({len(rows) / elapsed:.0f} frames/s); converged "
        f"{nconv}/{len(rows)}; marker RMS mean {rms.mean() * 1e3:.2f} mm, max "
        f"{rms.max() * 1e3:.2f} mm")  # fmt: skip
    # the coordinates' spread for that marker noise, in q order (OpenSim coordinates are scalar)
    from .inverse_kinematics import _dof_layout

    qv = np.asarray(_dof_layout(skel))
    sd = np.zeros_like(q)
    sd[:, qv[qv >= 0]] = np.asarray(res.coordinate_sd)[:, qv >= 0]
    rot = np.array([c.motion_type == "rotational" for c in info.coordinates])
    shown = np.where(rot, np.degrees(sd), sd * 1e3)
    med = np.median(shown, axis=0)
    # ranked among the angles (degrees and millimetres do not compare), else the translations
    pool = rot if (rot & (med > 0)).any() else ~rot
    weak = [i for i in np.argsort(-med) if med[i] > 0 and pool[i]][:3]
    say(f"least determined by the markers ({marker_noise * 1e3:g} mm noise moves them, median "
        "over frames): " + ", ".join(
            f"{info.coordinate_names[i]} {med[i]:.2g} {'deg' if rot[i] else 'mm'}" for i in weak
        ))  # fmt: skip
    result = IKToolResult(
        time=prob["time"],
        coordinate_names=info.coordinate_names,
        q=q,
        result=res,
        total_squared_error=total,
        marker_error_rms=rms,
        marker_error_max=mx,
        markers_in_use=tuple(n for n, u in zip(skel.marker_names, in_use, strict=True) if u),
        solve_seconds=elapsed,
        coordinate_sd=sd,
    )
    order = list(info.osim_order)
    labels = tuple(info.coordinate_names[i] for i in order)
    if out_file is not None:
        out_file.parent.mkdir(parents=True, exist_ok=True)
        write_coordinates(out_file, info, prob["time"], q)
        result.files.append(out_file)
        say(f"wrote {out_file}")

    def table_out(suffix, time_, labels_, data, title, in_degrees=False):
        path = Path(res_dir) / f"{st.name or 'ik'}_ik_{suffix}.sto"
        path.parent.mkdir(parents=True, exist_ok=True)
        write_sto(path, time_, labels_, data, name=title, in_degrees=in_degrees)
        result.files.append(path)
        say(f"wrote {path}")

    if st.report_errors and res_dir is not None:
        table_out(
            "marker_errors",
            prob["time"],
            ("total_squared_error", "marker_error_RMS", "marker_error_max"),
            np.column_stack([total, rms, mx]),
            "Model Marker Errors from IK",
        )
        sd_table = coordinates_to_degrees(
            Table(labels=labels, data=sd[:, order], time=prob["time"]),
            {c.name: c.motion_type for c in info.coordinates},
        )
        table_out(
            "coordinate_sd",
            sd_table.time,
            sd_table.labels,
            sd_table.data,
            f"Coordinate standard deviation for {marker_noise * 1e3:g} mm marker noise",
            in_degrees=True,
        )
    if st.report_marker_locations and res_dir is not None:
        # OpenSim's table: the model's markers in use at the solution, ground frame [m]
        from .io.opensim import world_to_osim

        pos = np.asarray(world_to_osim(res.marker_positions))[:, in_use]  # (T, n_in_use, 3)
        names = [n for n, u in zip(skel.marker_names, in_use, strict=True) if u]
        table_out(
            "model_marker_locations",
            prob["time"],
            tuple(f"{n}_{a}" for n in names for a in ("tx", "ty", "tz")),
            pos.reshape(pos.shape[0], -1),
            "Model Marker Locations from IK",
        )
    return result


# ---------------------------------------------------------------------------------------------
# scaling


@dataclass
class ScaleToolResult:
    """What :func:`run_scale_setup` computed and wrote.

    Attributes:
        factors: scale factors by segment, (3,) each.
        measurements: one :class:`jaxbio.scaling.MeasurementResult` per measurement.
        mass_before, mass_after: total model mass before and after scaling [kg].
        q_static: inverse kinematics of the static pose (q order, radians), or None.
        static_rms_before, static_rms_after: marker RMS of the static pose [m] before and after
            marker placement (markers in the placer's task set), or NaN.
        markers: final marker locations by name: ``(parent frame, location (3,))``.
        document: the final model document (``xml.etree`` element).
        files: paths written.
    """

    factors: dict
    measurements: list
    mass_before: float
    mass_after: float
    q_static: np.ndarray | None
    static_rms_before: float
    static_rms_after: float
    markers: dict
    document: object
    files: list[Path] = field(default_factory=list)


def _load_document(root):
    """Load a model document (an ``xml.etree`` element) with jaxbio's .osim reader."""
    import tempfile

    from .io.opensim import load_osim_with_info
    from .scaling import write_osim

    with tempfile.TemporaryDirectory() as tmp:
        path = write_osim(root, Path(tmp) / "model.osim")
        return load_osim_with_info(path)


def _model_marker_positions(skel, info, q=None):
    import jax.numpy as jnp

    from .io.opensim import expand_coupled
    from .kinematics import marker_positions

    q = info.default_q if q is None else q
    x = np.asarray(marker_positions(skel, expand_coupled(info, jnp.asarray(q))))
    return {n: x[i] for i, n in enumerate(skel.marker_names)}


def _redirect(path, out_dir):
    if path is None or out_dir is None:
        return path
    return Path(out_dir) / Path(path).name


def run_scale_setup(
    setup,
    *,
    model=None,
    marker_set=None,
    markers=None,
    mass=None,
    out=None,
    out_dir=None,
    tol: float = 1e-8,
    progress=None,
) -> ScaleToolResult:
    """Run an OpenSim ``ScaleTool`` setup file (module docstring of :mod:`jaxbio.scaling`).

    Args:
        setup: the setup XML.
        model: generic model (.osim), replaces ``GenericModelMaker/model_file``.
        marker_set: marker set (.xml), replaces ``GenericModelMaker/marker_set_file``.
        markers: static trial (.trc), replaces the ``marker_file`` of both steps.
        mass: subject mass [kg], replaces ``mass`` (<= 0: keep the scaled masses).
        out: the final model (.osim): the MarkerPlacer's ``output_model_file`` (the
            ModelScaler's if marker placement is off).
        out_dir: folder for every other output the setup names (same file names).
        tol: step tolerance of the static-pose inverse kinematics [rad or m].
        progress: callable taking a message string (default: silent).

    Returns:
        :class:`ScaleToolResult`.

    Raises:
        FileNotFoundError: a file named by the setup or the arguments does not exist.
        ValueError: inconsistent setup or files (the message says which).
    """
    import xml.etree.ElementTree as ET

    import jax.numpy as jnp

    from .io.opensim import osim_to_world
    from .io.opensim_files import read_trc
    from .io.opensim_setup import read_scale_setup
    from .scaling import (
        apply_marker_set,
        average_frames,
        compute_scale_factors,
        osim_body_names,
        osim_marker_entries,
        place_markers,
        remove_markers,
        scale_osim_tree,
        set_marker_locations,
        write_osim,
    )
    from .trials import Trial

    say = progress or _quiet
    st = read_scale_setup(_need_file(setup, "`setup`"))
    gm = st.generic_model_maker
    model_file = _need_file(model if model is not None else gm.model_file, "generic model file")
    doc = ET.parse(model_file).getroot()
    ms_file = marker_set if marker_set is not None else gm.marker_set_file
    if ms_file is not None:
        names = apply_marker_set(doc, ET.parse(_need_file(ms_file, "marker set file")).getroot())
        say(f"marker set {Path(ms_file).name}: {len(names)} markers")
    subject_mass = float(mass) if mass is not None else st.mass
    skel, info = _load_document(doc)
    bodies = osim_body_names(doc)
    say(f"generic model {model_file.name}: {len(bodies)} bodies, {skel.nq} coordinates, "
        f"{len(skel.marker_names)} markers")  # fmt: skip
    files: list[Path] = []
    factors = {b: np.ones(3) for b in ["ground", *bodies]}
    report: list = []
    mass_before = mass_after = float(np.sum(np.asarray(skel.mass)))
    scaler, placer = st.model_scaler, st.marker_placer
    final_from_placer = placer is not None and placer.apply
    if scaler is not None and scaler.apply:
        trial = None
        if "measurements" in scaler.scaling_order and any(m.apply for m in scaler.measurements):
            mf = markers if markers is not None else scaler.marker_file
            trial = read_trc(_need_file(mf, "ModelScaler marker_file"))
        model_markers = _model_marker_positions(skel, info)
        factors, report = compute_scale_factors(scaler, ["ground", *bodies], model_markers, trial)
        for r in report:
            if np.isfinite(r.factor):
                say(f"measurement {r.name}: {r.factor:.6f}")
            else:
                say(f"measurement {r.name}: not used ({r.note})")
        summary = scale_osim_tree(
            doc,
            factors,
            preserve_mass_distribution=scaler.preserve_mass_distribution,
            subject_mass=subject_mass,
            model_name=st.name or None,
        )
        mass_before, mass_after = summary["mass_before"], summary["mass_after"]
        say(f"scaled {summary['bodies']} bodies, {summary['frames']} frames, "
            f"{summary['markers']} markers, {summary['functions']} joint functions; mass "
            f"{mass_before:.3f} -> {mass_after:.3f} kg")  # fmt: skip
        target = out if (out is not None and not final_from_placer) else None
        scaled_out = target or _redirect(scaler.output_model_file, out_dir)
        if scaled_out is not None:
            files.append(write_osim(doc, scaled_out))
        scale_out = _redirect(scaler.output_scale_file, out_dir)
        if scale_out is not None:
            files.append(write_osim(_scale_set_document(factors), scale_out))
        skel, info = _load_document(doc)
    q_static = None
    rms_before = rms_after = float("nan")
    if final_from_placer:
        mf = markers if markers is not None else placer.marker_file
        static = read_trc(_need_file(mf, "MarkerPlacer marker_file"))
        t0, t1 = placer.time_range
        if not np.isfinite(t0):
            t0 = float(static.time[0])
        if not np.isfinite(t1):
            t1 = float(static.time[-1])
        avg = average_frames(static.markers, static.time, t0, t1)
        gone = remove_markers(doc, static.marker_names)
        if gone:
            say(f"removed {len(gone)} model markers that the static trial lacks")
        skel, info = _load_document(doc)
        # OpenSim's MarkerPlacer solves the IK of the recorded row nearest the start time
        # (its MarkersReference holds the raw table) and moves the markers onto the average
        i0 = int(np.argmin(np.abs(np.asarray(static.time) - t0)))
        one = Trial(
            time=np.asarray(static.time)[i0 : i0 + 1],
            marker_names=static.marker_names,
            markers=np.asarray(static.markers)[i0 : i0 + 1],
            rate=static.rate,
        )
        ctable = coordinate_table(
            placer.tasks, placer.coordinate_file, "MarkerPlacer coordinate_file"
        )
        prob = ik_problem(skel, info, one, placer.tasks, ctable)
        res = solve_ik_problem(skel, prob, tol=tol, first_iter=400)
        q_static = np.asarray(res.q[0])
        rms_before = float(res.marker_rms[0])
        entries = osim_marker_entries(doc)
        targets = np.asarray(osim_to_world(jnp.asarray(avg)))
        names = list(static.marker_names)
        t_model = np.full((len(skel.marker_names), 3), np.nan)
        movable = np.zeros(len(skel.marker_names), bool)
        for k, n in enumerate(skel.marker_names):
            if n in names:
                t_model[k] = targets[names.index(n)]
            movable[k] = n in entries and not entries[n]["fixed"]
        moved = place_markers(skel, q_static, t_model, movable)
        new_pos = np.asarray(moved.marker_pos)
        locs = {
            n: new_pos[k]
            for k, n in enumerate(skel.marker_names)
            if movable[k] and np.isfinite(t_model[k]).all()
        }
        set_marker_locations(doc, locs)
        skel, info = _load_document(doc)
        from .inverse_kinematics import marker_errors

        _, rms_after, _ = marker_errors(
            skel, jnp.asarray(q_static), jnp.asarray(prob["targets"][0]), prob["weights"]
        )
        rms_after = float(rms_after)
        say(f"static pose: marker RMS {rms_before * 1e3:.2f} mm; moved {len(locs)} markers; "
            f"RMS after placement {rms_after * 1e3:.2f} mm")  # fmt: skip
        final = out if out is not None else _redirect(placer.output_model_file, out_dir)
        if final is not None:
            files.append(write_osim(doc, final))
        mk_out = _redirect(placer.output_marker_file, out_dir)
        if mk_out is not None:
            files.append(write_osim(_marker_set_document(doc), mk_out))
        mot_out = _redirect(placer.output_motion_file, out_dir)
        if mot_out is not None:
            files.append(write_coordinates(mot_out, info, one.time, q_static[None], "static pose"))
    for f in files:
        say(f"wrote {f}")
    final_markers = {n: (e["frame"], e["location"]) for n, e in osim_marker_entries(doc).items()}
    return ScaleToolResult(
        factors=factors,
        measurements=report,
        mass_before=mass_before,
        mass_after=mass_after,
        q_static=q_static,
        static_rms_before=rms_before,
        static_rms_after=rms_after,
        markers=final_markers,
        document=doc,
        files=files,
    )


def _scale_set_document(factors):
    import xml.etree.ElementTree as ET

    root = ET.Element("OpenSimDocument", Version="40000")
    objs = ET.SubElement(ET.SubElement(root, "ScaleSet", name="ScaleSet"), "objects")
    for name, f in factors.items():
        sc = ET.SubElement(objs, "Scale")
        ET.SubElement(sc, "scales").text = " ".join(repr(float(v)) for v in f)
        ET.SubElement(sc, "segment").text = name
        ET.SubElement(sc, "apply").text = "true"
    return root


def _marker_set_document(model_doc):
    import copy
    import xml.etree.ElementTree as ET

    root = ET.Element("OpenSimDocument", Version="40000")
    ms = ET.SubElement(root, "MarkerSet", name="markerset")
    objs = ET.SubElement(ms, "objects")
    model = model_doc if model_doc.tag == "Model" else model_doc.find("Model")
    for m in model.findall("MarkerSet/objects/Marker"):
        objs.append(copy.deepcopy(m))
    return root


# ---------------------------------------------------------------------------------------------
# command line


def _configure_jax(cache: bool) -> None:
    """Application-edge JAX settings of the ``ik`` and ``scale`` commands.

    float64 (the solver tolerances), and JAX's persistent compilation cache in
    ``$JAXBIO_CACHE_DIR`` (default ``~/.cache/jaxbio/jax``) so that a second run of the same
    model skips the compilation; ``--no-cache`` turns the cache off.
    """
    import jax

    jax.config.update("jax_enable_x64", True)
    if cache:
        folder = os.environ.get("JAXBIO_CACHE_DIR") or str(Path.home() / ".cache/jaxbio/jax")
        try:
            Path(folder).mkdir(parents=True, exist_ok=True)
            jax.config.update("jax_compilation_cache_dir", folder)
            jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        except OSError:
            pass  # an unwritable cache folder only costs the compilation


def _fail(cmd: str, msg: str, code: int) -> int:
    print(f"jaxbio {cmd}: error: {msg}", file=sys.stderr)
    return code


def _ik_handler(args) -> int:
    _configure_jax(not args.no_cache)
    say = _Say(args.quiet)
    try:
        res = run_ik_setup(
            args.setup,
            model=args.model,
            markers=args.markers,
            out=args.out,
            results_dir=args.results_dir,
            tol=args.tol,
            max_iter=args.max_iter,
            progress=say,
            marker_noise=args.marker_noise * 1e-3,
        )
    except (FileNotFoundError, ValueError, NotImplementedError) as e:
        return _fail("ik", str(e), 2 if isinstance(e, FileNotFoundError | ValueError) else 1)
    if not args.quiet:
        conv = np.asarray(res.result.converged)
        print(
            f"{len(res.time)} frames, {res.q.shape[1]} coordinates, {len(res.markers_in_use)} "
            f"markers; marker RMS {res.marker_error_rms.mean() * 1e3:.2f} mm (mean), "
            f"{res.marker_error_rms.max() * 1e3:.2f} mm (max frame); "
            f"{int(conv.sum())}/{conv.size} frames converged; {res.solve_seconds:.1f} s"
        )
        for f in res.files:
            print(f"wrote {f}")
    return 0 if bool(np.all(np.asarray(res.result.converged))) else 1


def _scale_handler(args) -> int:
    _configure_jax(not args.no_cache)
    say = _Say(args.quiet)
    try:
        res = run_scale_setup(
            args.setup,
            model=args.model,
            marker_set=args.marker_set,
            markers=args.markers,
            mass=args.mass,
            out=args.out,
            out_dir=args.out_dir,
            progress=say,
        )
    except (FileNotFoundError, ValueError, NotImplementedError) as e:
        return _fail("scale", str(e), 2 if isinstance(e, FileNotFoundError | ValueError) else 1)
    if not args.quiet:
        for name, f in res.factors.items():
            if not np.allclose(f, 1.0):
                print(f"{name:12s} {f[0]:.6f} {f[1]:.6f} {f[2]:.6f}")
        print(f"mass {res.mass_before:.3f} -> {res.mass_after:.3f} kg")
        if res.q_static is not None:
            print(
                f"static pose marker RMS {res.static_rms_before * 1e3:.2f} mm, after placement "
                f"{res.static_rms_after * 1e3:.2f} mm"
            )
        for f in res.files:
            print(f"wrote {f}")
    return 0


def add_parser(subparsers) -> None:
    """Register the ``ik`` and ``scale`` subcommands."""
    p = subparsers.add_parser(
        "ik",
        help="inverse kinematics from an OpenSim IK setup file",
        description="Run an OpenSim InverseKinematicsTool setup (.xml) unchanged: paths in "
        "the setup are relative to its folder; the flags override them (relative to the "
        "current folder). Writes the .mot (degrees, OpenSim's coordinate order) and, with "
        "report_errors, the marker-error .sto.",
    )
    p.add_argument("--setup", required=True, help="OpenSim IK setup file (.xml)")
    p.add_argument("--model", help="model (.osim), replaces the setup's model_file")
    p.add_argument("--markers", help="marker file (.trc), replaces the setup's marker_file")
    p.add_argument("--out", help="motion file (.mot), replaces the setup's output_motion_file")
    p.add_argument(
        "--results-dir",
        help="folder of the marker-error table (default: the folder of --out, else the "
        "setup's results_directory)",
    )
    p.add_argument(
        "--tol", type=float, default=1e-6, help="step tolerance [rad or m] (default 1e-6)"
    )
    p.add_argument("--max-iter", type=int, default=30, help="iterations per frame (default 30)")
    p.add_argument(
        "--marker-noise",
        type=float,
        default=1.0,
        help="marker noise [mm] for the coordinates' standard deviations (default 1)",
    )
    p.add_argument(
        "--no-cache", action="store_true", help="do not use the persistent compilation cache"
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no progress or summary output")
    p.set_defaults(func=_ik_handler)

    p = subparsers.add_parser(
        "scale",
        help="scale a generic OpenSim model from a ScaleTool setup file",
        description="Run an OpenSim ScaleTool setup (.xml): measurement and manual scale "
        "factors, scaled bodies, frames, markers and joint functions, masses, then marker "
        "placement on the static trial. Paths in the setup are relative to its folder; the "
        "flags override them (relative to the current folder).",
    )
    p.add_argument("--setup", required=True, help="OpenSim ScaleTool setup file (.xml)")
    p.add_argument("--model", help="generic model (.osim), replaces GenericModelMaker/model_file")
    p.add_argument("--marker-set", help="marker set (.xml), replaces marker_set_file")
    p.add_argument("--markers", help="static trial (.trc), replaces both marker_file entries")
    p.add_argument("--mass", type=float, help="subject mass [kg], replaces mass")
    p.add_argument("--out", help="final scaled model (.osim)")
    p.add_argument(
        "--out-dir", help="folder for the other outputs the setup names (same file names)"
    )
    p.add_argument(
        "--no-cache", action="store_true", help="do not use the persistent compilation cache"
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no progress or summary output")
    p.set_defaults(func=_scale_handler)


if __name__ == "__main__":  # pragma: no cover
    import argparse

    parser = argparse.ArgumentParser(prog="jaxbio")
    add_parser(parser.add_subparsers(dest="command"))
    a = parser.parse_args()
    sys.exit(a.func(a))
