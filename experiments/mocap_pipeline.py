"""Motion capture to joint moments: C3D or TRC + GRF -> scale -> IK -> filter -> ID -> tables.

The whole pipeline with jaxbio's public API, run by default on the OpenSim Rajagopal (2016)
walking inputs (``shared/data/opensim_rajagopal2016_walk_inputs``) and the generic
``Rajagopal2016.osim``:

1. **inputs**: the walking trial is a ``.trc`` with an ExternalLoads ``.xml`` (whose
   ``datafile`` is the ground-reaction ``.mot``), or a ``.c3d``: read by
   :func:`jaxbio.read_c3d`, short marker gaps filled (:func:`jaxbio.gaps.fill_gaps`) and
   exported as TRC + GRF MOT + ExternalLoads XML (:func:`jaxbio.io.c3d.export_opensim`). The
   static trial is a ``.trc`` or a ``.c3d`` (converted to ``.trc``).
2. **body mass**: ``--mass``, or the mean vertical ground reaction over one complete gait
   cycle of the recording divided by g (:func:`body_mass_from_grf`).
3. **scale**: the shipped ScaleTool setup (its marker-placement task set) with a measurement
   set of marker-pair distances on the static trial (:data:`MEASUREMENTS`), the subject mass
   and the masses distributed as in the generic model, run by
   :func:`jaxbio.cli_ik.run_scale_setup` (scale factors, scaled model, marker placement).
4. **IK**: the shipped IK setup on the scaled model (:func:`jaxbio.cli_ik.run_ik_setup`),
   marker error per frame as OpenSim reports it.
5. **filter**: zero-lag Butterworth low-pass of the independent coordinates
   (:func:`jaxbio.signals.lowpass`, 6 Hz, fourth order overall), coupled coordinates
   recomputed from their couplers.
6. **ID**: :func:`jaxbio.opensim_id.run_id_tool` on the filtered coordinates with the
   measured ExternalLoads, over the span of the recorded foot contacts (or ``--time-range``).
7. **outputs**: ``peak_moments.csv`` (hip, knee, ankle), ``marker_rms.csv`` (per frame),
   ``summary.json`` (numbers and stage timings) and ``angles_moments.png``, all written into
   a temporary folder that replaces ``--out`` only when every stage has succeeded.

    python experiments/mocap_pipeline.py [--out DIR] [--trial walk.c3d --static static.c3d]
"""

import argparse
import csv
import json
import math
import sys
import time
import xml.etree.ElementTree as ET
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
WALK = DATA / "opensim_rajagopal2016_walk_inputs"
GENERIC = DATA / "opensim_models_generic" / "Models" / "Rajagopal" / "Rajagopal2016.osim"
DEFAULT_TRIAL = WALK / "ExpData" / "motion_capture_walk.trc"
DEFAULT_GRF = WALK / "ID" / "grf_walk.xml"
GRAVITY = 9.80665

# (name, marker pairs, bodies, axes): the measurement set of the scale step, for the marker
# names of the Rajagopal walking data (pelvis from the ASIS/PSIS, limb segments from the
# distances between the markers over their end joints, torso from shoulder to ASIS)
MEASUREMENTS: tuple[tuple[str, tuple[tuple[str, str], ...], tuple[str, ...], str], ...] = (
    ("pelvis_width", (("R.ASIS", "L.ASIS"),), ("pelvis",), "Z"),
    ("pelvis_depth", (("R.ASIS", "R.PSIS"), ("L.ASIS", "L.PSIS")), ("pelvis",), "X Y"),
    ("femur_r", (("R.ASIS", "R.Knee"),), ("femur_r", "patella_r"), "X Y Z"),
    ("femur_l", (("L.ASIS", "L.Knee"),), ("femur_l", "patella_l"), "X Y Z"),
    ("tibia_r", (("R.Knee", "R.Ankle"),), ("tibia_r",), "X Y Z"),
    ("tibia_l", (("L.Knee", "L.Ankle"),), ("tibia_l",), "X Y Z"),
    ("foot_r", (("R.Heel", "R.Toe"),), ("talus_r", "calcn_r", "toes_r"), "X Y Z"),
    ("foot_l", (("L.Heel", "L.Toe"),), ("talus_l", "calcn_l", "toes_l"), "X Y Z"),
    ("torso", (("R.Shoulder", "R.ASIS"), ("L.Shoulder", "L.ASIS")), ("torso",), "X Y Z"),
    ("humerus_r", (("R.Shoulder", "R.Elbow"),), ("humerus_r",), "X Y Z"),
    ("humerus_l", (("L.Shoulder", "L.Elbow"),), ("humerus_l",), "X Y Z"),
    ("forearm_r", (("R.Elbow", "R.Wrist"),), ("ulna_r", "radius_r", "hand_r"), "X Y Z"),
    ("forearm_l", (("L.Elbow", "L.Wrist"),), ("ulna_l", "radius_l", "hand_l"), "X Y Z"),
)

# generalised forces of the table and the figure: (label, coordinate stem); the side is added
JOINTS = (
    ("hip flexion", "hip_flexion"),
    ("hip adduction", "hip_adduction"),
    ("hip rotation", "hip_rotation"),
    ("knee flexion", "knee_angle"),
    ("ankle dorsiflexion", "ankle_angle"),
)


# ---------------------------------------------------------------------------------------------
# helpers


def body_mass_from_grf(
    time: np.ndarray,
    vertical: Mapping[str, np.ndarray],
    *,
    threshold: float = 20.0,
    gravity: float = GRAVITY,
) -> tuple[float, tuple[float, float]]:
    """Body mass from the mean vertical ground reaction over one complete gait cycle.

    Over a whole gait cycle of steady walking the mean vertical ground reaction equals the
    body weight (the vertical momentum returns to its value). A cycle of foot A runs from one
    of its strikes to the next, one stride period later (the period is the median interval
    between successive strikes of a foot). It counts as completely recorded when the total
    vertical force is above ``threshold`` throughout (walking has no flight phase) and the
    other foot is loaded at both ends (the double supports are on the plates): a foot that
    steps off the plates fails one of these.

    Args:
        time: sample times [s], (n,), uniformly spaced.
        vertical: upward ground reaction of each foot [N] by name, (n,) each; at least two.
        threshold: force [N] at which a foot counts as loaded.
        gravity: gravitational acceleration [m/s^2].

    Returns:
        ``(mass [kg], (start, end) [s])`` of the first completely recorded cycle.

    Raises:
        ValueError: on shapes that do not match, fewer than two feet, no foot with two strikes
            or no completely recorded cycle (then give the mass).
    """
    from jaxbio.events import detect_contacts

    t = np.asarray(time, dtype=float)
    if t.ndim != 1 or t.shape[0] < 3:
        raise ValueError(f"`time` must have shape (n,) with n >= 3, got {t.shape}")
    if len(vertical) < 2:
        raise ValueError(f"`vertical` must hold at least two feet, got {list(vertical)}")
    forces = {}
    for name, f in vertical.items():
        f = np.asarray(f, dtype=float)
        if f.shape != t.shape:
            raise ValueError(f"`vertical['{name}']` must have shape {t.shape}, got {f.shape}")
        forces[name] = f
    rate = 1.0 / float(np.median(np.diff(t)))
    strikes = {
        n: detect_contacts(f, rate, threshold, t0=float(t[0])).foot_strike
        for n, f in forces.items()
    }
    intervals = np.concatenate([np.diff(s) for s in strikes.values()])
    if intervals.size == 0:
        raise ValueError(
            "no foot has two recorded strikes, so the stride period is unknown; give the body mass"
        )
    period = float(np.median(intervals))
    total = sum(forces.values())
    for name, s_list in strikes.items():
        others = [f for n, f in forces.items() if n != name]
        for s in s_list:
            a, b = s, s + period
            if b > t[-1]:
                continue
            inside = (t >= a) & (t < b)
            ends = [int(np.argmin(np.abs(t - x))) for x in (a, b)]
            if np.all(total[inside] >= threshold) and all(
                f[k] >= threshold for f in others for k in ends
            ):
                return float(total[inside].mean() / gravity), (float(a), float(b))
    raise ValueError(
        "no gait cycle is completely on the force plates (a foot is off the plates during "
        "every cycle); give the body mass"
    )


def peak_table(labels: Sequence[str], tau: np.ndarray, mass: float) -> list[dict[str, float | str]]:
    """Largest positive and negative moment of the hip, knee and ankle coordinates.

    Args:
        labels: inverse-dynamics column labels (``<coordinate>_moment``).
        tau: generalised forces, (nframe, len(labels)) [N m].
        mass: body mass [kg] for the normalised columns.

    Returns:
        One row per joint and side with ``joint``, ``side``, ``column``, ``max_Nm``,
        ``min_Nm``, ``max_Nm_per_kg`` and ``min_Nm_per_kg``.

    Raises:
        ValueError: if ``tau`` does not have one column per label or a column is missing.
    """
    tau = np.asarray(tau, dtype=float)
    if tau.ndim != 2 or tau.shape[1] != len(labels):
        raise ValueError(
            f"`tau` must have shape (nframe, {len(labels)}) (one column per label), got {tau.shape}"
        )
    rows = []
    for side in ("r", "l"):
        for joint, stem in JOINTS:
            col = f"{stem}_{side}_moment"
            if col not in labels:
                raise ValueError(f"`labels`: no column '{col}'; columns are {list(labels)}")
            x = tau[:, list(labels).index(col)]
            rows.append(
                dict(
                    joint=joint,
                    side=side,
                    column=col,
                    max_Nm=float(x.max()),
                    min_Nm=float(x.min()),
                    max_Nm_per_kg=float(x.max() / mass),
                    min_Nm_per_kg=float(x.min() / mass),
                )
            )
    return rows


def _is_inside(path: Path, folder: Path) -> bool:
    path, folder = path.resolve(), folder.resolve()
    return path == folder or folder in path.parents


def _need(path: Path, what: str) -> Path:
    if not Path(path).is_file():
        raise FileNotFoundError(
            f"`{what}`: no such file: {path} (the default data live in {DATA}; give the path "
            f"with --{what.replace('_', '-')})"
        )
    return Path(path)


def _scale_setup(template: Path, folder: Path, *, model, marker_set, static, mass) -> Path:
    """The shipped ScaleTool setup with its files filled in and the measurement set added."""
    from jaxbio.io.opensim_files import read_trc

    t_static = float(read_trc(static).time[0])
    window = f" {t_static!r} {t_static + 0.1!r}"  # the first 0.1 s of the static trial
    root = ET.parse(template).getroot()
    tool = root.find("ScaleTool")
    if tool is None:
        raise ValueError(f"`scale_setup`: {template} holds no <ScaleTool>")

    def put(parent: ET.Element, tag: str, text: str) -> None:
        node = parent.find(tag)
        if node is None:
            node = ET.SubElement(parent, tag)
        node.text = text

    put(tool, "mass", repr(float(mass)))
    gmm = tool.find("GenericModelMaker")
    put(gmm, "model_file", str(Path(model).resolve()))
    put(gmm, "marker_set_file", str(Path(marker_set).resolve()) if marker_set else "Unassigned")
    scaler = tool.find("ModelScaler")
    put(scaler, "apply", "true")
    put(scaler, "scaling_order", " measurements")
    put(scaler, "marker_file", str(Path(static).resolve()))
    put(scaler, "time_range", window)
    put(scaler, "preserve_mass_distribution", "true")
    put(scaler, "output_model_file", "model_scaled_only.osim")
    put(scaler, "output_scale_file", "scale_factors.xml")
    mset = scaler.find("MeasurementSet")
    if mset is None:
        mset = ET.SubElement(scaler, "MeasurementSet")
    objects = mset.find("objects")
    if objects is None:
        objects = ET.SubElement(mset, "objects")
    objects.clear()
    for name, pairs, bodies, axes in MEASUREMENTS:
        m = ET.SubElement(objects, "Measurement", name=name)
        ET.SubElement(m, "apply").text = "true"
        mp = ET.SubElement(ET.SubElement(m, "MarkerPairSet"), "objects")
        for a, b in pairs:
            ET.SubElement(ET.SubElement(mp, "MarkerPair"), "markers").text = f" {a} {b}"
        bs = ET.SubElement(ET.SubElement(m, "BodyScaleSet"), "objects")
        for body in bodies:
            ET.SubElement(ET.SubElement(bs, "BodyScale", name=body), "axes").text = f" {axes}"
    placer = tool.find("MarkerPlacer")
    put(placer, "apply", "true")
    put(placer, "marker_file", str(Path(static).resolve()))
    put(placer, "time_range", window)
    put(placer, "output_model_file", "model_scaled.osim")
    put(placer, "output_motion_file", "static_pose.mot")
    put(placer, "output_marker_file", "markerset_scaled.xml")
    path = folder / "scale_setup.xml"
    ET.ElementTree(root).write(path, encoding="UTF-8", xml_declaration=True)
    return path


def _c3d_to_opensim(path: Path, folder: Path, stem: str, *, static: bool, say) -> dict:
    """Read a C3D, fill short gaps and write TRC (+ GRF MOT and ExternalLoads XML)."""
    from jaxbio import read_c3d
    from jaxbio.gaps import fill_gaps
    from jaxbio.io.c3d import export_opensim
    from jaxbio.io.opensim_files import write_trc

    trial = read_c3d(path)
    nan_before = int(np.isnan(trial.markers).any(-1).sum())
    trial.markers = fill_gaps(trial.markers, trial.rate, max_gap_s=0.1)
    nan_after = int(np.isnan(trial.markers).any(-1).sum())
    say(f"{path.name}: {trial.nframe} frames at {trial.rate:g} Hz, {len(trial.marker_names)} "
        f"markers, {len(trial.plates)} plates; missing samples {nan_before} -> {nan_after} "
        "after filling gaps up to 0.1 s")  # fmt: skip
    folder.mkdir(parents=True, exist_ok=True)
    if static:
        return dict(trc=write_trc(folder / f"{stem}.trc", trial))
    info = export_opensim(trial, folder, stem)
    if info.get("skipped"):
        say(f"plates left out of the ExternalLoads: {info['skipped']}")
    return dict(trc=Path(info["trc"]), xml=Path(info["xml"]) if "xml" in info else None)


def _filter_coordinates(model, ik, cutoff_hz: float) -> np.ndarray:
    """Low-pass the independent coordinates of an IK result, recompute the coupled ones."""
    import jax
    import jax.numpy as jnp

    from jaxbio import signals
    from jaxbio.io.opensim import expand_coupled

    _, info = model
    q = np.asarray(ik.q, dtype=float)
    rate = 1.0 / float(np.median(np.diff(ik.time)))
    free = [i for i in range(q.shape[1]) if i not in set(info.dependent_indices)]
    out = q.copy()
    out[:, free] = signals.lowpass(q[:, free], cutoff_hz, rate, order=2)
    if info.dependent_indices:
        out = np.asarray(jax.vmap(lambda x: expand_coupled(info, x))(jnp.asarray(out)))
    return out


def _write_motion(path: Path, model, time_s, q) -> Path:
    from jaxbio.io.opensim_files import Table, coordinates_to_degrees, write_mot

    _, info = model
    order = list(info.osim_order)
    kinds = {c.name: c.motion_type for c in info.coordinates}
    labels = tuple(info.coordinate_names[i] for i in order)
    table = coordinates_to_degrees(Table(labels=labels, data=q[:, order], time=time_s), kinds)
    return write_mot(path, table.time, table.labels, table.data, in_degrees=True)


def _write_csv(path: Path, rows: list[dict]) -> Path:
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()})
    return path


def _figure(path: Path, model, ik_time, q_filt, id_run, mass: float) -> Path:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    _, info = model
    labels, idx = _id_columns(model)
    tau = np.asarray(id_run.result.tau)[:, idx]
    fig = Figure(figsize=(11, 6), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, 3, sharex=True)
    shown = (("hip flexion", "hip_flexion"), ("knee flexion", "knee_angle"),
             ("ankle dorsiflexion", "ankle_angle"))  # fmt: skip
    for k, (title, stem) in enumerate(shown):
        for side, color in (("r", "#d62728"), ("l", "#1f77b4")):
            name = f"{stem}_{side}"
            axes[0, k].plot(ik_time, np.degrees(q_filt[:, info.q_index(name)]), color=color,
                            label="right" if side == "r" else "left")  # fmt: skip
            axes[1, k].plot(id_run.times, tau[:, labels.index(f"{name}_moment")] / mass,
                            color=color)  # fmt: skip
        axes[0, k].set_title(title)
        axes[1, k].set_xlabel("time [s]")
        for ax in axes[:, k]:
            ax.axvspan(id_run.times[0], id_run.times[-1], color="0.92", zorder=0)
            ax.axhline(0.0, color="0.5", lw=0.6)
    axes[0, 0].set_ylabel("angle [deg]")
    axes[1, 0].set_ylabel("moment [N m/kg]")
    axes[0, 0].legend(frameon=False)
    fig.suptitle(
        f"filtered IK angles and inverse-dynamics moments / body mass ({mass:.1f} kg); grey: "
        "inverse-dynamics window"
    )
    fig.savefig(path, dpi=110)
    return path


def _id_columns(model) -> tuple[list[str], list[int]]:
    from jaxbio.opensim_id import generalized_force_labels

    labels, idx = generalized_force_labels(model)
    return list(labels), list(idx)


# ---------------------------------------------------------------------------------------------
# the pipeline


def run(args: argparse.Namespace, out: Path, say: Callable[[str], None]) -> dict:
    """Run every stage, writing into the folder ``out``; returns the summary.

    Args:
        args: the parsed command line (see :func:`main`).
        out: an existing, empty folder.
        say: progress callable.

    Returns:
        The summary dict (also written as ``summary.json``).
    """
    import jax

    jax.config.update("jax_enable_x64", True)
    from jaxbio import opensim_id as oid
    from jaxbio.cli_ik import run_ik_setup, run_scale_setup
    from jaxbio.io.opensim import load_osim_with_info

    timings: dict[str, float] = {}
    clock = [time.perf_counter()]

    def done(stage: str, msg: str) -> None:
        timings[stage] = time.perf_counter() - clock[0]
        say(f"{stage}: {msg} [{timings[stage]:.1f} s]")
        clock[0] = time.perf_counter()

    # 1. inputs
    trial, static, loads = Path(args.trial), Path(args.static), args.grf
    if trial.suffix.lower() == ".c3d":
        conv = _c3d_to_opensim(trial, out / "inputs", trial.stem, static=False, say=say)
        trial = conv["trc"]
        if loads is None and conv["xml"] is None:
            raise ValueError(f"`trial`: {args.trial} has no force plates; give --grf")
        loads = loads if loads is not None else conv["xml"]
    if loads is None:
        if Path(args.trial).resolve() != DEFAULT_TRIAL.resolve():
            raise ValueError(f"`grf`: the .trc trial {args.trial} needs its ExternalLoads .xml")
        loads = DEFAULT_GRF
    loads = _need(Path(loads), "grf")
    if static.suffix.lower() == ".c3d":
        static = _c3d_to_opensim(static, out / "inputs", static.stem, static=True, say=say)["trc"]
    done("inputs", f"trial {trial.name}, static {static.name}, loads {loads.name}")

    # 2. body mass
    from jaxbio.io.opensim_files import read_table
    from jaxbio.io.opensim_setup import external_loads_over_time, read_external_loads

    ext = read_external_loads(loads)
    if ext.datafile is None:
        raise ValueError(f"`grf`: {loads} names no <datafile>")
    grf = read_table(_need(ext.datafile, "grf"))
    series = external_loads_over_time(ext, grf)
    vertical = {s.name: s.force[:, 1] for s in series if s.force_expressed_in == "ground"}
    cycle = None
    if args.mass is not None:
        mass = float(args.mass)
        done("mass", f"{mass:.2f} kg (given)")
    else:
        mass, cycle = body_mass_from_grf(grf.time, vertical)
        done("mass", f"{mass:.2f} kg from the mean vertical GRF over the gait cycle "
             f"{cycle[0]:.3f} to {cycle[1]:.3f} s")  # fmt: skip

    # 3. scale
    (out / "scale").mkdir()
    setup = _scale_setup(Path(args.scale_setup), out / "scale", model=args.model,
                         marker_set=args.marker_set, static=static, mass=mass)  # fmt: skip
    scaled = out / "model_scaled.osim"
    sc = run_scale_setup(setup, out=scaled, out_dir=out / "scale")
    changed = {k: v for k, v in sc.factors.items() if not np.allclose(v, 1.0)}
    done("scale", f"{len(changed)} bodies scaled, mass {sc.mass_before:.2f} -> "
         f"{sc.mass_after:.2f} kg, static pose marker RMS {sc.static_rms_after * 1e3:.1f} mm "
         "after placement")  # fmt: skip

    # 4. IK
    ik = run_ik_setup(Path(args.ik_setup), model=scaled, markers=trial, out=out / "ik.mot",
                      results_dir=out)  # fmt: skip
    rms = np.asarray(ik.marker_error_rms)
    conv = int(np.asarray(ik.result.converged).sum())
    done("ik", f"{len(ik.time)} frames, {len(ik.markers_in_use)} markers, converged "
         f"{conv}/{len(ik.time)}, marker RMS mean {rms.mean() * 1e3:.2f} mm, max "
         f"{rms.max() * 1e3:.2f} mm")  # fmt: skip

    # 5. filter
    model = load_osim_with_info(scaled)
    q_filt = _filter_coordinates(model, ik, args.cutoff)
    _write_motion(out / "ik_filtered.mot", model, ik.time, q_filt)
    done("filter", f"{args.cutoff:g} Hz zero-lag Butterworth on {q_filt.shape[1]} coordinates")

    # 6. ID
    if args.time_range is not None:
        t_range = tuple(float(x) for x in args.time_range)
    else:
        from jaxbio.events import detect_contacts

        # the span of the recorded contacts (an end not observed: the end of the data)
        rate = 1.0 / float(np.median(np.diff(grf.time)))
        t0, t1 = float(ik.time[0]), float(ik.time[-1])
        spans = np.concatenate(
            [np.zeros((0, 2))]
            + [detect_contacts(f, rate, t0=float(grf.time[0])).contacts for f in vertical.values()]
        )
        if spans.size:
            lo = np.where(np.isnan(spans[:, 0]), grf.time[0], spans[:, 0]).min()
            hi = np.where(np.isnan(spans[:, 1]), grf.time[-1], spans[:, 1]).max()
            t0, t1 = max(float(lo), t0), min(float(hi), t1)
        t_range = (t0, t1)
    settings = oid.IDSettings(
        model_file=scaled,
        coordinates_file=out / "ik_filtered.mot",
        external_loads_file=loads,
        cutoff_hz=None,
        time_range=t_range,
        forces_to_exclude=("Muscles", "Actuators"),
        output_file=out / "inverse_dynamics.sto",
    )
    id_run = oid.run_id_tool(settings)
    done("id", f"{id_run.times.shape[0]} frames, {id_run.times[0]:.3f} to "
         f"{id_run.times[-1]:.3f} s")  # fmt: skip

    # 7. tables and figure
    labels, idx = _id_columns(model)
    tau = np.asarray(id_run.result.tau)[:, idx]
    peaks = peak_table(labels, tau, mass)
    _write_csv(out / "peak_moments.csv", peaks)
    _write_csv(
        out / "marker_rms.csv",
        [
            dict(time_s=float(t), rms_mm=float(r) * 1e3, max_mm=float(m) * 1e3)
            for t, r, m in zip(ik.time, rms, ik.marker_error_max, strict=True)
        ],
    )
    if not args.no_plot:
        _figure(out / "angles_moments.png", model, ik.time, q_filt, id_run, mass)
    done("outputs", "peak_moments.csv, marker_rms.csv" + ("" if args.no_plot else
         ", angles_moments.png"))  # fmt: skip

    ankle = {p["side"]: -p["min_Nm_per_kg"] for p in peaks if p["joint"] == "ankle dorsiflexion"}
    summary = dict(
        inputs=dict(
            trial=str(trial),
            static=str(static),
            external_loads=str(loads),
            generic_model=str(args.model),
        ),
        mass_kg=mass,
        mass_cycle_s=cycle,
        scale_factors={k: [float(x) for x in v] for k, v in changed.items()},
        static_marker_rms_mm=sc.static_rms_after * 1e3,
        ik_marker_rms_mm=dict(mean=float(rms.mean() * 1e3), max=float(rms.max() * 1e3)),
        ik_marker_max_mm=float(np.max(ik.marker_error_max) * 1e3),
        ik_converged=[conv, len(ik.time)],
        cutoff_hz=args.cutoff,
        id_time_range_s=[float(id_run.times[0]), float(id_run.times[-1])],
        peak_plantarflexion_Nm_per_kg=ankle,
        peak_moments=peaks,
        timings_s=timings,
    )
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def _add_file_options(ap: argparse.ArgumentParser, *options: tuple[str, Path, str]) -> None:
    """Add ``(flag, default path, help)`` options, in order; the defaults become strings."""
    for flag, default, help_text in options:
        ap.add_argument(flag, default=str(default), help=help_text)


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--out",
        default=str(ROOT / "outputs" / "mocap_pipeline"),
        help="output folder (replaced atomically; default outputs/mocap_pipeline)",
    )
    ap.add_argument("--overwrite", action="store_true", help="replace a non-empty --out")
    ap.add_argument(
        "--trial",
        default=str(DEFAULT_TRIAL),
        help="walking trial, .trc or .c3d",
    )
    ap.add_argument(
        "--grf",
        default=None,
        help="ExternalLoads .xml (default: the one exported from a .c3d trial, or the data set's "
        "with the default trial)",
    )
    _add_file_options(
        ap,
        ("--static", WALK / "ExpData" / "static_walk_1.trc", "static trial, .trc or .c3d"),
        ("--model", GENERIC, "generic OpenSim model (.osim)"),
        (
            "--marker-set",
            WALK / "Scale" / "markerset_walk_preScale.xml",
            "marker set (.xml) applied to the generic model",
        ),
        (
            "--scale-setup",
            WALK / "Scale" / "scale_setup_walk.xml",
            "ScaleTool setup whose marker-placement tasks are used",
        ),
        (
            "--ik-setup",
            WALK / "IK" / "ik_setup_walk.xml",
            "InverseKinematicsTool setup (task weights, time range)",
        ),
    )
    ap.add_argument(
        "--mass",
        type=float,
        default=None,
        help="body mass [kg] (default: from the GRF over one gait cycle)",
    )
    ap.add_argument(
        "--cutoff", type=float, default=6.0, help="coordinate low-pass cutoff [Hz] (default 6)"
    )
    ap.add_argument(
        "--time-range",
        type=float,
        nargs=2,
        metavar=("START", "END"),
        help="inverse-dynamics time range [s] (default: the recorded contacts)",
    )
    ap.add_argument("--no-plot", action="store_true", help="skip the figure")
    return ap


def main(argv: Sequence[str] | None = None) -> int:
    """Command line entry point; returns the exit status (0 on success).

    Args:
        argv: arguments (default ``sys.argv[1:]``).
    """
    from jaxbio.studies import OutputExistsError, atomic_output_dir

    args = _parser().parse_args(argv)
    t0 = time.perf_counter()

    def say(msg: str) -> None:
        print(f"[{time.perf_counter() - t0:6.1f} s] {msg}", file=sys.stderr, flush=True)

    out = Path(args.out)
    try:
        for what in ("trial", "static", "model", "scale_setup", "ik_setup"):
            _need(Path(getattr(args, what)), what)
        if args.grf is not None:
            _need(Path(args.grf), "grf")
        if args.mass is not None and not (math.isfinite(args.mass) and args.mass > 0):
            raise ValueError(f"`--mass` must be a positive number [kg], got {args.mass}")
        if not (math.isfinite(args.cutoff) and args.cutoff > 0):
            raise ValueError(f"`--cutoff` must be a positive frequency [Hz], got {args.cutoff}")
        names = ("trial", "static", "model", "marker_set", "scale_setup", "ik_setup", "grf")
        for what in names:
            path = getattr(args, what)
            if path is not None and _is_inside(Path(path).parent, out):
                raise ValueError(
                    f"`--out` ({out}) must not be an input folder or hold one (--"
                    f"{what.replace('_', '-')} is {path}): the output folder is replaced as "
                    "a whole; choose another output folder"
                )
        with atomic_output_dir(out, overwrite=args.overwrite) as tmp:
            summary = run(args, tmp, say)
    except (FileNotFoundError, ValueError, NotImplementedError, OutputExistsError) as e:
        print(f"mocap_pipeline: error: {e}", file=sys.stderr)
        return 2
    rms = summary["ik_marker_rms_mm"]
    print(f"mass {summary['mass_kg']:.2f} kg; IK marker RMS {rms['mean']:.2f} mm mean, "
          f"{rms['max']:.2f} mm max; ID {summary['id_time_range_s'][0]:.3f} to "
          f"{summary['id_time_range_s'][1]:.3f} s")  # fmt: skip
    print(f"{'joint':20s} side  max [N m/kg]  min [N m/kg]")
    for p in summary["peak_moments"]:
        print(f"{p['joint']:20s} {p['side']:4s} {p['max_Nm_per_kg']:12.3f}  "
              f"{p['min_Nm_per_kg']:12.3f}")  # fmt: skip
    print("timings: " + ", ".join(f"{k} {v:.1f} s" for k, v in summary["timings_s"].items()))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
