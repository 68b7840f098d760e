r"""``jaxbio identify CONFIG.toml``: identify segment parameters, joint centres and the ML GRF.

::

    jaxbio identify configs/identify_synthetic.toml [--out DIR] [--overwrite] [--set K=V]

The configuration (TOML, validated by :data:`SCHEMA`, errors name the key) gives the model
source (MJCF, ``.osim``), the data (a synthetic study with known truth, or an OpenSim trial:
coordinates ``.mot`` + external loads ``.xml``), the free parameters, loss weights, priors,
optimiser, steps and precision, and the output folder. The pipeline:

1. **joint centres** (optional, needs markers): over-determinate kinematics: marker error at the
   least-squares pose of every frame (variable projection) over the joint-centre offsets;
2. **kinematics**: inverse kinematics with the calibrated skeleton (synthetic), the given
   coordinates (OpenSim), or jaxbio's IK of the OpenSim trial's markers after the model's
   markers are registered on the trial itself (``opensim.ik_setup``; the coordinates are
   written as ``ik.mot``); the same zero-lag low-pass on kinematics and forces (forces
   recorded faster than the frames are low-passed at their own rate first), quintic-spline
   derivatives;
3. **segment parameters**: masses, CoM offsets and (optionally) the medial-lateral ground
   reaction by CoM-trajectory error + root residuals + priors (:func:`jaxbio.identification.fit`);
4. **report**: the identified model (MJCF with the source file's inertial values and body
   positions replaced, when the source is MJCF), ``parameters.toml``, ``summary.json``
   (estimates, uncertainties, flags, loss history, errors vs truth, residual RMS before/after,
   ML force RMS), plots (loss, CoM trajectory before/after per axis, ML force, parameter
   changes with 2-SE bars).

The output folder is written atomically and a non-empty one is refused unless ``--overwrite``.
Exit status 0 on success, 1 when the run fails, 2 for a usage error.
"""

import dataclasses
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from .config import ConfigError, Option, Table, apply_overrides, load_toml, validate

__all__ = ["SCHEMA", "add_parser", "load_config", "run"]

EXIT_OK, EXIT_FAILURE, EXIT_USAGE = 0, 1, 2


def _opt(kind, default, doc="", **kw):
    return Option(kind, default, doc, **kw)


SCHEMA = Table(
    {
        "model": Table(
            {
                "source": _opt(
                    str,
                    "mjcf",
                    "model kind: a file ('mjcf', 'osim') or 'template' (the de Leva whole-body "
                    "model of jaxbio.templates.whole_body_model)",
                    choices=("mjcf", "osim", "template"),
                ),
                "path": _opt(
                    str,
                    "../shared/bench/human44.xml",
                    "model file (relative to the config; not used by 'template')",
                ),
                "body_mass": _opt(float, 75.0, "template: body mass [kg]", positive=True),
                "stature": _opt(float, 1.75, "template: body height [m]", positive=True),
                "sex": _opt(str, "male", "template: de Leva table", choices=("male", "female")),
                "markers": _opt(
                    str,
                    "auto",
                    "markers: 'auto' (3 per body) or 'model' (the file's)",
                    choices=("auto", "model"),
                ),
                "contact_bodies": _opt(
                    list, ["r_foot", "l_foot"], "bodies carrying ground loads", item=str
                ),
            },
            doc="the model (its numbers are the prior: anthropometric tables)",
        ),
        "synthetic": Table(
            {
                "enabled": _opt(bool, False, "generate trials from a perturbed truth model"),
                "generator": _opt(
                    str,
                    "kinematic",
                    "how the trials are made consistent: 'kinematic' (the floating base "
                    "integrated under the loads a root PD law asks for; every trial kind) or "
                    "'mjx' (MuJoCo MJX forward simulation with foot-floor contact; standing "
                    "kinds, template model)",
                    choices=("kinematic", "mjx"),
                ),
                "seed": _opt(int, 0, "random seed"),
                "trials": _opt(
                    list,
                    ["cmj", "squat", "arm_swing", "somersault", "gait", "sway"],
                    "trial kinds (jaxbio.identification.synthetic.design)",
                    item=str,
                ),
                "rate": _opt(float, 250.0, "sample rate [Hz]", positive=True),
                "excitation": _opt(
                    float,
                    0.08,
                    "amplitude of the random joint motion added to every trial [rad] (0.2 at 3 Hz "
                    "already asks the floor for non-physiological loads)",
                    minimum=0.0,
                ),
                "excitation_hz": _opt(
                    float, 1.5, "highest frequency of that random motion [Hz]", positive=True
                ),
                "mass_rel": _opt(
                    float, 0.2, "true masses differ by up to this fraction", minimum=0.0
                ),
                "com_rel": _opt(
                    float, 0.2, "true CoM coordinates differ by up to this fraction", minimum=0.0
                ),
                "com_abs": _opt(float, 0.01, "plus up to this many metres", minimum=0.0),
                "joint_range": _opt(
                    list, [0.01, 0.03], "joint-centre offset range [m]", item=float, length=2
                ),
                "axis_deg": _opt(
                    float,
                    0.0,
                    "tilt the axis of every single-hinge joint (knees, elbows...) by up to this "
                    "many degrees (0: table axes)",
                    minimum=0.0,
                ),
                "noise": _opt(bool, True, "add measurement noise"),
                "marker_sd": _opt(float, 1e-3, "marker noise SD [m]", minimum=0.0),
                "force_rel": _opt(float, 0.01, "force noise SD relative to the force", minimum=0.0),
                "force_abs": _opt(float, 2.0, "force noise SD [N]", minimum=0.0),
                "use_true_kinematics": _opt(
                    bool, False, "use the generator's q, qd, qdd (skips IK/filtering; for checks)"
                ),
            },
            doc="synthetic ground truth",
        ),
        "opensim": Table(
            {
                "enabled": _opt(bool, False, "read an OpenSim trial"),
                "coordinates": _opt(
                    str,
                    "",
                    "coordinates (.mot), relative to the config; not needed with ik_setup",
                ),
                "ik_setup": _opt(
                    str,
                    "",
                    "OpenSim IK setup (.xml): compute the coordinates with jaxbio's IK from its "
                    "markers and tasks instead of reading them",
                ),
                "markers": _opt(str, "", "marker file (.trc) replacing the IK setup's"),
                "register_markers": _opt(
                    bool,
                    True,
                    "with ik_setup: first place the model's tracked markers on the segments "
                    "from the trial itself (free offsets, every 10th frame), then IK",
                ),
                "marker_sd": _opt(
                    float,
                    0.03,
                    "prior SD of the marker offsets in that registration [m]",
                    positive=True,
                ),
                "external_loads": _opt(str, "", "ExternalLoads (.xml), relative to the config"),
                "start": _opt(float, None, "first time [s]"),
                "end": _opt(float, None, "last time [s]"),
                "segments": _opt(
                    float,
                    0.0,
                    "split the range into trials of this length [s] (0: one)",
                    minimum=0.0,
                ),
                "split_in_flight": _opt(
                    bool,
                    True,
                    "move each trial boundary into the nearest flight phase (no contact "
                    "loaded) within min(0.25 s, segments/4), where the ML force is known to "
                    "be zero: at a boundary inside stance it is nearly collinear with the "
                    "trial's initial CoM velocity",
                ),
                "unmeasured_support": _opt(
                    str,
                    "drop",
                    "frames where the kinematics need more vertical support than the loads "
                    "measure (a foot off the force plates): left out (drop), refused (error) "
                    "or used anyway (keep)",
                    choices=("drop", "error", "keep"),
                ),
            },
            doc="recorded OpenSim trial",
        ),
        "kinematics": Table(
            {
                "joint_centres": _opt(bool, True, "identify joint centres from markers first"),
                "frame_stride": _opt(
                    int, 10, "use every n-th frame for the joint centres", minimum=1
                ),
                "ik_iterations": _opt(
                    int, 3, "Gauss-Newton steps of the per-frame pose refinement", minimum=1
                ),
                "steps": _opt(int, 20, "optimiser steps", minimum=1),
                "joint_sd": _opt(
                    float, 0.02, "prior SD of joint-centre offsets [m]", positive=True
                ),
                "joint_axes": _opt(
                    list,
                    [],
                    "also free the hinge axes of these bodies, each jointed by one hinge "
                    "(e.g. ['r_shank', 'l_shank']); ['*']: every such body",
                    item=str,
                ),
                "axis_sd": _opt(
                    float, 0.1, "prior SD of the hinge-axis tilts [rad]", positive=True
                ),
                "marker_sigma": _opt(float, 1e-3, "nominal marker noise [m]", positive=True),
                "prior_weight": _opt(float, 1.0, "weight of the prior", minimum=0.0),
            },
            doc="stage 1: joint centres",
        ),
        "preprocess": Table(
            {
                "cutoff": _opt(
                    float,
                    12.0,
                    "low-pass cutoff for kinematics and forces [Hz], 0 = none",
                    minimum=0.0,
                ),
                "trim": _opt(
                    float, 0.1, "seconds dropped at both ends after filtering [s]", minimum=0.0
                ),
            },
            doc="stage 2: filtering",
        ),
        "identify": Table(
            {
                "masses": _opt(bool, True, "free segment masses (total fixed)"),
                "com": _opt(bool, True, "free CoM offsets"),
                "com_axes": _opt(str, "xyz", "free CoM axes (body frame)"),
                "com_param": _opt(
                    str,
                    "moment",
                    "free quantity of a CoM: first moment m c (moment) or offset",
                    choices=("moment", "offset"),
                ),
                "inertia": _opt(
                    str, "scale", "inertia model", choices=("fixed", "scale", "cholesky")
                ),
                "estimate_ml": _opt(
                    bool, True, "estimate the medial-lateral GRF (ignore its measurement)"
                ),
                "ml_axis": _opt(
                    int, 1, "world axis of the medial-lateral force (1 = y)", minimum=0, maximum=2
                ),
                "knot_spacing": _opt(
                    float, 0.04, "spline knot spacing of the ML force [s]", positive=True
                ),
                "knot_refine": _opt(
                    float,
                    0.2,
                    "halve the ML spline's knot spacing within this many seconds of a contact "
                    "change (touchdown, take-off) [s]; 0: uniform knots",
                    minimum=0.0,
                ),
                "integrator": _opt(
                    str, "numerov", "CoM integrator", choices=("numerov", "trapezoid")
                ),
                "min_mass": _opt(
                    float, 0.0, "free only segments heavier than this [kg]", minimum=0.0
                ),
                "bodies": _opt(
                    list,
                    [],
                    "free only these segments' masses and CoMs (empty: all above min_mass); "
                    "e.g. ['torso'] with masses = false for an RRA-like torso CoM adjustment",
                    item=str,
                ),
                "ml_shape": _opt(
                    str,
                    "vertical",
                    "ML force = measured vertical force x spline ('vertical') or spline x "
                    "contact flag ('contact')",
                    choices=("vertical", "contact"),
                ),
                "ml_refine": _opt(
                    bool, True, "re-estimate the ML force by GLS with the segments fixed"
                ),
                "ml_ar_window": _opt(
                    float,
                    0.04,
                    "prewhiten the GLS re-estimate by AR(p) models of the first fit's "
                    "residuals, p = this window x the frame rate (at most 32 lags) [s]; "
                    "0: AR(1)",
                    minimum=0.0,
                ),
                "ml_smooth_evidence": _opt(
                    bool,
                    True,
                    "after the GLS, scale each trial's ML-force smoothing by maximum "
                    "marginal likelihood (evidence) and solve again",
                ),
                "ml_se_segments": _opt(
                    bool,
                    True,
                    "the ML force's SE after the GLS re-estimate includes the uncertainty of "
                    "the segment parameters held fixed there (two-step covariance)",
                ),
                "ml_smooth_transitions": _opt(
                    bool,
                    True,
                    "with ml_smooth_evidence and knot_refine > 0: the knots within knot_refine "
                    "of a contact change get a smoothing scale of their own (also by evidence)",
                ),
                "ml_se_check": _opt(
                    str,
                    "scale",
                    "'scale': estimate the other horizontal force component (measured) the "
                    "same way, segments fixed, and scale each trial's ML-force SE by that "
                    "check's RMS error / SE ratio where above 1; 'report': the check only; "
                    "'none' (e.g. for force data without that component)",
                    choices=("none", "report", "scale"),
                ),
                "transition_mask": _opt(
                    float,
                    0.05,
                    "root residuals ignored this long around contact changes [s]",
                    minimum=0.0,
                ),
                "reweight": _opt(
                    bool, True, "refit with SDs from the residuals and their correlation time"
                ),
                "angmom_phases": _opt(
                    str,
                    "all",
                    "where the angular-momentum term (weights.angmom) applies: 'flight' "
                    "(conservation in each flight phase: no loads, no force noise) or 'all' "
                    "(against the integrated moments of the loads)",
                    choices=("flight", "all"),
                ),
                "angmom_window": _opt(
                    float,
                    0.0,
                    "with angmom_phases = 'all': windows of this length [s], each with its own "
                    "initial angular momentum (0: one per trial)",
                    minimum=0.0,
                ),
                "angmom_margin": _opt(
                    float,
                    1.5,
                    "flight frames closer than this many cutoff periods "
                    "(1 / preprocess.cutoff) to a frame in contact are left out of the "
                    "angular-momentum term (the low-pass spreads take-off and landing)",
                    minimum=0.0,
                ),
            },
            doc="stage 3: segment parameters",
        ),
        "priors": Table(
            {
                "mass_sd": _opt(
                    float, 0.2, "prior SD of masses (fraction of the table value)", positive=True
                ),
                "com_sd": _opt(float, 0.02, "prior SD of CoM offsets [m]", positive=True),
            },
        ),
        "weights": Table(
            {
                "com": _opt(float, 1.0, "CoM-trajectory term", minimum=0.0),
                "root": _opt(float, 1.0, "root-residual term", minimum=0.0),
                "angmom": _opt(
                    float,
                    0.0,
                    "angular-momentum term: the whole-body angular momentum about the CoM "
                    "against the integral of the loads' moments (velocities only)",
                    minimum=0.0,
                ),
                "prior": _opt(float, 1.0, "prior term", minimum=0.0),
                "smooth": _opt(float, 1.0, "ML-force smoothness term", minimum=0.0),
                "sigma_com": _opt(float, 2e-3, "nominal CoM-trajectory error [m]", positive=True),
                "sigma_force": _opt(float, 20.0, "nominal root force residual [N]", positive=True),
                "sigma_moment": _opt(
                    float, 5.0, "nominal root moment residual [N m]", positive=True
                ),
                "sigma_angmom": _opt(
                    float, 0.5, "nominal angular-momentum error [N m s]", positive=True
                ),
                "root_components": _opt(
                    list,
                    [0, 1, 2, 3, 4, 5],
                    "root residuals used (force x y z, moment x y z)",
                    item=int,
                ),
                "sigma_smooth": _opt(
                    float, 20.0, "ML spline second-difference scale [N]", positive=True
                ),
            },
        ),
        "optimiser": Table(
            {
                "name": _opt(str, "lm", "optimiser", choices=("lm", "adam+lbfgs")),
                "steps": _opt(int, 60, "maximum steps", minimum=1),
                "tol": _opt(float, 1e-9, "relative tolerance on the objective", positive=True),
                "learning_rate": _opt(
                    float, 1e-2, "Adam learning rate (adam+lbfgs)", positive=True
                ),
            },
        ),
        "precision": _opt(
            str, "float64", "floating-point precision", choices=("float64", "float32")
        ),
        "output": Table(
            {
                "folder": _opt(str, "outputs/identify", "output folder"),
                "plots": _opt(bool, True, "write plots"),
            },
        ),
    },
    doc="jaxbio identify configuration",
)


def load_config(path: str | os.PathLike, overrides=()) -> dict:
    """Read and validate an identify configuration (``ConfigError`` lists every problem)."""
    data = apply_overrides(load_toml(path), list(overrides))
    cfg = validate(data, SCHEMA, source=str(path))
    if cfg["synthetic"]["enabled"] == cfg["opensim"]["enabled"]:
        raise ConfigError(
            ["exactly one of synthetic.enabled and opensim.enabled must be true"], str(path)
        )
    if cfg["synthetic"]["enabled"] and cfg["synthetic"]["generator"] == "mjx":
        _check_mjx(cfg, str(path))
    return cfg


def _check_mjx(cfg, source: str) -> None:
    """What the ``'mjx'`` generator needs of the model and the trials."""
    from .identification.mjx_trials import STANDING_KINDS

    mc, sc = cfg["model"], cfg["synthetic"]
    errors = []
    if mc["source"] != "template":
        errors.append(
            f"synthetic.generator: 'mjx' needs model.source = 'template' (its feet carry the "
            f"contact spheres), got {mc['source']!r}"
        )
    bad = [k for k in sc["trials"] if k not in STANDING_KINDS]
    if bad:
        errors.append(
            f"synthetic.trials: the 'mjx' generator simulates standing trials "
            f"({', '.join(STANDING_KINDS)}), got {', '.join(bad)}"
        )
    if sorted(mc["contact_bodies"]) != ["l_foot", "r_foot"]:
        errors.append(
            f"model.contact_bodies: the 'mjx' generator records the feet, ['r_foot', 'l_foot'], "
            f"got {mc['contact_bodies']}"
        )
    if cfg["precision"] != "float64":
        errors.append(
            f"precision: the 'mjx' generator simulates in float64, got {cfg['precision']!r}"
        )
    if errors:
        raise ConfigError(errors, source)


# ---- small writers ------------------------------------------------------------------------
def _atomic_write(path: Path, data: bytes | str) -> None:
    path = Path(path)
    mode = "wb" if isinstance(data, bytes) else "w"
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, mode) as f:
            f.write(data)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | np.integer):
        return str(int(v))
    if isinstance(v, float | np.floating):
        f = float(v)
        if math.isnan(f):
            return "nan"
        if math.isinf(f):
            return "inf" if f > 0 else "-inf"
        return repr(f)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list | tuple | np.ndarray):
        return "[" + ", ".join(_toml_value(x) for x in np.asarray(v).tolist()) + "]"
    raise TypeError(f"cannot write {type(v).__name__} to TOML")


def to_toml(tables: dict) -> str:
    """Minimal TOML writer: ``{table: {key: value}}`` with nested tables one level deep."""
    lines = []
    for name, tab in tables.items():
        lines.append(f"[{name}]")
        sub = {}
        for k, v in tab.items():
            if isinstance(v, dict):
                sub[k] = v
            else:
                lines.append(f"{json.dumps(k) if not k.isidentifier() else k} = {_toml_value(v)}")
        lines.append("")
        for k, t in sub.items():
            lines.append(f'[{name}."{k}"]')
            for kk, vv in t.items():
                lines.append(f"{kk} = {_toml_value(vv)}")
            lines.append("")
    return "\n".join(lines)


def write_mjcf(source: Path, skel, dest: Path) -> None:
    """Copy MJCF ``source`` with the inertial values and positions of ``skel``.

    Every body's inertial (mass, CoM, full inertia), body position, hinge axes and site (marker)
    positions are replaced by those of ``skel`` (bodies/joints/sites matched by name).

    Bodies of ``skel`` must have no rotated inertial frames in the source (the written
    ``fullinertia`` is in the body frame); markers missing from the source are added as sites.
    """
    import xml.etree.ElementTree as ET

    tree = ET.parse(source)
    root = tree.getroot()
    bodies = {b.get("name"): b for b in root.iter("body")}
    sites = {s.get("name"): s for s in root.iter("site")}
    fmt = lambda a: " ".join(f"{float(x):.10g}" for x in np.ravel(a))  # noqa: E731
    for i, name in enumerate(skel.body_names):
        el = bodies.get(name)
        if el is None:
            continue
        el.set("pos", fmt(skel.body_pos[i]))
        inert = el.find("inertial")
        if inert is None:
            inert = ET.SubElement(el, "inertial")
        for k in ("quat", "axisangle", "euler", "xyaxes", "zaxis", "diaginertia"):
            inert.attrib.pop(k, None)
        J = np.asarray(skel.inertia[i])
        inert.set("pos", fmt(skel.com[i]))
        inert.set("mass", f"{float(skel.mass[i]):.10g}")
        inert.set("fullinertia", fmt([J[0, 0], J[1, 1], J[2, 2], J[0, 1], J[0, 2], J[1, 2]]))
    joints = {j.get("name"): j for j in root.iter("joint")}
    for jt in skel.joints:
        el = joints.get(jt.name)
        if el is not None and jt.kind == "hinge":
            el.set("axis", fmt(jt.axis))
    for k, name in enumerate(skel.marker_names):
        el = sites.get(name)
        if el is None:
            parent = bodies.get(skel.body_names[skel.marker_body[k]])
            if parent is None:
                continue
            el = ET.SubElement(parent, "site", {"name": name, "size": "0.008"})
        el.set("pos", fmt(skel.marker_pos[k]))
    ET.indent(tree)
    _atomic_write(dest, ET.tostring(root, encoding="unicode"))


def write_osim_inertia(source: Path, skel, dest: Path) -> list[str]:
    """Copy OpenSim model ``source`` with the masses, CoMs and inertias of ``skel``.

    Bodies are matched by name; their ``mass``, ``mass_center`` and ``inertia`` (about the CoM,
    body frame: jaxbio keeps OpenSim's body axes, so the numbers carry over unchanged) are
    replaced, in OpenSim 4 (``inertia``) or 3 (``inertia_xx`` ...) form, whichever the file
    has. Joint frames are left as they are (identified joint centres are in
    ``parameters.toml``).

    Returns:
        The names of the bodies written.
    """
    import xml.etree.ElementTree as ET

    tree = ET.parse(source)
    idx = {n: i for i, n in enumerate(skel.body_names)}
    fmt = lambda a: " ".join(f"{float(x):.12g}" for x in np.ravel(a))  # noqa: E731
    done = []
    for b in tree.getroot().iter("Body"):
        i = idx.get(b.get("name"))
        if i is None:
            continue
        J = np.asarray(skel.inertia[i], dtype=np.float64)
        six = [J[0, 0], J[1, 1], J[2, 2], J[0, 1], J[0, 2], J[1, 2]]
        values = {"mass": fmt([skel.mass[i]]), "mass_center": fmt(skel.com[i])}
        legacy = b.find("inertia_xx") is not None
        if legacy:
            keys = ("inertia_xx", "inertia_yy", "inertia_zz", "inertia_xy", "inertia_xz")
            values.update({k: fmt([v]) for k, v in zip((*keys, "inertia_yz"), six, strict=True)})
        else:
            values["inertia"] = fmt(six)
        for tag, text in values.items():
            node = b.find(tag)
            if node is None:
                node = ET.SubElement(b, tag)
            node.text = text
        done.append(b.get("name"))
    _atomic_write(dest, ET.tostring(tree.getroot(), encoding="unicode"))
    return done


# ---- pipeline -----------------------------------------------------------------------------
def _load_model(cfg, base_dir: Path):
    from .identification import synthetic as syn

    mc = cfg["model"]
    info = None
    if mc["source"] == "template":
        from .templates import whole_body_model

        skel = whole_body_model(mc["body_mass"], mc["stature"], mc["sex"])
        if mc["markers"] == "auto":
            skel = syn.auto_markers(skel)
        return skel, info, None
    path = (base_dir / mc["path"]).resolve()
    if not path.is_file():
        raise ConfigError([f"model.path: no such file: {str(path)!r}"], "config")
    if mc["source"] == "mjcf":
        from .io.mjcf import load_mjcf

        skel = load_mjcf(str(path), warn=False)
    else:
        from .io.opensim import load_osim_with_info

        skel, info = load_osim_with_info(str(path))
    if cfg["model"]["markers"] == "auto":
        skel = syn.auto_markers(skel)
    return skel, info, path


def _batch_kwargs(cfg, skel):
    return dict(
        transition_mask=cfg["identify"]["transition_mask"],
        contact_bodies=tuple(cfg["model"]["contact_bodies"]),
        knot_spacing=cfg["identify"]["knot_spacing"] if cfg["identify"]["estimate_ml"] else None,
        knot_refine=cfg["identify"]["knot_refine"],
        estimate_ml=cfg["identify"]["estimate_ml"],
        ml_axis=cfg["identify"]["ml_axis"],
        ml_shape=cfg["identify"]["ml_shape"],
    )


def synthetic_data(cfg, base, say):
    """Truth model and noisy trials of the ``[synthetic]`` table."""
    from .identification import synthetic as syn

    sc = cfg["synthetic"]
    rng = np.random.default_rng(sc["seed"])
    truth = syn.perturb(
        base,
        rng,
        mass_rel=sc["mass_rel"],
        com_rel=sc["com_rel"],
        com_abs=sc["com_abs"],
        joint_range=tuple(sc["joint_range"]),
        axis_deg=sc["axis_deg"],
        axis_rng=np.random.default_rng((sc["seed"], 1)),
    )
    designs = [
        syn.design(k, base, rng, amp=sc["excitation"], fmax=sc["excitation_hz"])
        for k in sc["trials"]
    ]
    if sc["generator"] == "mjx":
        trials = _mjx_trials(cfg, truth, designs, say)
    else:
        trials = syn.simulate(
            truth.skeleton,
            designs,
            rate=sc["rate"],
            contact_bodies=tuple(cfg["model"]["contact_bodies"]),
        )
    out = []
    for tr in trials:
        if sc["noise"]:
            tr = syn.add_noise(
                tr,
                rng,
                marker_sd=sc["marker_sd"],
                force_rel=sc["force_rel"],
                force_abs=sc["force_abs"],
            )
        else:
            tr = dict(tr)
            for k in ("force", "cop", "moment", "markers", "contact"):
                tr[f"true_{k}"] = tr[k]
        out.append(tr)
    say(
        f"synthetic: {len(out)} trials ({', '.join(t['name'] for t in out)}), "
        f"{sum(len(t['time']) for t in out)} frames at {sc['rate']:g} Hz"
    )
    return truth, out


def _mjx_trials(cfg, truth, designs, say):
    """The ``[synthetic]`` trials simulated by MJX with foot-floor contact."""
    from .identification import mjx_trials
    from .templates import foot_contact_spheres, whole_body_model

    mc, sc = cfg["model"], cfg["synthetic"]
    # sphere centres in the foot frames, from the template's heel and toe markers (the
    # identification's markers may be the automatic ones)
    contacts = foot_contact_spheres(whole_body_model(mc["body_mass"], mc["stature"], mc["sex"]))
    return mjx_trials.simulate(
        truth.skeleton,
        designs,
        contacts=contacts,
        rate=sc["rate"],
        contact_bodies=tuple(mc["contact_bodies"]),
        say=say,
    )


def calibrate_joint_centres(cfg, base, trials, say, progress=True):
    """Stage 1: joint-centre offsets from markers (variable projection over per-frame poses).

    Returns (solution, per-trial IK with the base model).
    """
    from .identification import losses as L
    from .identification import params as PM
    from .identification import preprocess as pre
    from .identification.fit import fit

    kc = cfg["kinematics"]
    t0 = time.time()
    q_nom = pre.inverse_kinematics_batch(base, [tr["markers"] for tr in trials])
    say(f"joint centres: IK with the table model ({time.time() - t0:.1f} s)")
    s = kc["frame_stride"]
    sub = [
        {"time": tr["time"][::s], "q": q[::s], "markers": tr["markers"][::s]}
        for tr, q in zip(trials, q_nom, strict=True)
    ]
    batch = L.make_batch(sub, base, contact_bodies=(), use_markers=True, cache_motion=False)
    pm = PM.param_map(
        base,
        masses=False,
        com=False,
        joint_centres=True,
        ntrial=batch.ntrial,
        trial_state=False,
        joint_sd=kc["joint_sd"],
        joint_axes=True if kc["joint_axes"] == ["*"] else kc["joint_axes"],
        axis_sd=kc["axis_sd"],
    )
    terms = [L.MarkerError(1.0, kc["marker_sigma"], iterations=kc["ik_iterations"])]
    if kc["prior_weight"] > 0:
        terms.append(L.Prior(kc["prior_weight"]))
    loss = L.Loss(tuple(terms))
    sol = fit(
        pm,
        loss,
        batch,
        skeleton=base,
        max_steps=kc["steps"],
        tol=1e-9,
        progress=progress,
        throw=False,
        # XLA's default optimisation: it compiled as fast as the fast-compile options here
        # (61 against 57 s) and its steps ran 20 % faster (stage 203 against 225 s)
        fast_compile=False,
    )
    say(
        f"joint centres: {sol.status} after {sol.steps} steps ({sol.wall_time:.1f} s): "
        f"{sol.message}"
    )
    return sol, pm, q_nom


def prepare_kinematics(cfg, skel, trials, say, q_init=None):
    """Stage 2: IK with ``skel``, filtering of kinematics and forces, derivatives."""
    from .identification import preprocess as pre

    fc = cfg["preprocess"]["cutoff"]
    out = []
    t0 = time.time()
    true_kin = cfg["synthetic"]["enabled"] and cfg["synthetic"]["use_true_kinematics"]
    if not true_kin:
        qf = None if q_init is None else [q[0] for q in q_init]
        q_ik = pre.inverse_kinematics_batch(skel, [tr["markers"] for tr in trials], q_first=qf)
    for k, tr in enumerate(trials):
        rate = 1.0 / (tr["time"][1] - tr["time"][0])
        if true_kin:
            q, qd, qdd = tr["q"], tr["qd"], tr["qdd"]
            force, cop, moment = tr["force"], tr["cop"], tr["moment"]
        else:
            q = q_ik[k]
            force, cop, moment = tr["force"], tr["cop"], tr["moment"]
            if fc > 0:
                q = pre.filter_q(skel, q, rate, fc)
                force, moment = _filter_loads(force, cop, moment, rate, fc)
            qd, qdd = pre.differentiate(skel, q, rate)
        d = dict(tr)
        if "q" in tr and cfg["synthetic"]["enabled"]:
            d["true_q"] = tr["q"]  # the generator's motion, for the truth's whole-body CoM
        d.update(q=q, qd=qd, qdd=qdd, force=force, cop=cop, moment=moment)
        if "true_force" in tr and fc > 0 and not true_kin:
            # the true force in the band the analysis keeps (the measured forces are low-passed
            # alike): the ML estimate is also compared with it
            tf = np.asarray(tr["true_force"])
            d["true_force_lowpass"] = pre.lowpass(tf.reshape(len(tf), -1), rate, fc).reshape(
                tf.shape
            )
        out.append(_trim(d, cfg["preprocess"]["trim"]))
    how = (
        "the generator's q, qd, qdd and loads"
        if true_kin
        else f"IK, {fc:g} Hz low-pass, spline derivatives"
    )
    say(
        f"kinematics: {how}, {cfg['preprocess']['trim']:g} s trimmed at both ends "
        f"({time.time() - t0:.1f} s)"
    )
    return out


def _filter_loads(force, cop, moment, rate, fc):
    """Low-pass of contact loads (T, C, 3).

    The force and its moment about the world origin are filtered (the CoP is undefined while
    unloaded, so it is not), then the free moment is recomputed about the unfiltered CoP so
    that the filtered wrench is exactly represented.
    """
    from .identification import preprocess as pre

    T, C, _ = force.shape
    mo = np.cross(cop, force) + moment
    f = pre.lowpass(force.reshape(T, -1), rate, fc).reshape(T, C, 3)
    mo = pre.lowpass(mo.reshape(T, -1), rate, fc).reshape(T, C, 3)
    return f, mo - np.cross(cop, f)


def _trim(tr: dict, seconds: float) -> dict:
    """Drop ``seconds`` at both ends of every per-frame array of a trial, time restarting at 0.

    Removes the end effects of filtering and spline differentiation.
    """
    t = np.asarray(tr["time"])
    n = t.size
    k = int(round(seconds / (t[1] - t[0]))) if seconds > 0 else 0
    if k == 0 or n - 2 * k < 8:
        return tr
    out = {}
    for key, v in tr.items():
        if isinstance(v, np.ndarray) and v.ndim >= 1 and v.shape[0] == n:
            out[key] = v[k : n - k]
        else:
            out[key] = v
    out["time"] = t[k : n - k] - t[k]
    return out


def identify_segments(cfg, skel, trials, say, progress=True):
    """Stage 3: masses, CoM offsets, initial CoM states and ML force."""
    import jax
    import jax.numpy as jnp

    from .identification import losses as L
    from .identification import params as PM
    from .identification.fit import AdamLBFGS, LevenbergMarquardt, fit

    ic, w = cfg["identify"], cfg["weights"]
    batch = L.make_batch(trials, skel, **_batch_kwargs(cfg, skel))
    # initial CoM state from kinematics (position at frame 0, velocity by a 5-frame fit)
    com = jax.vmap(jax.vmap(lambda mo: L.segment_com(skel, mo)[1]))(batch.motion)
    com = np.asarray(com)
    dt = np.asarray(batch.dt)
    c0 = com[:, 0]
    v0 = np.stack([np.polyfit(np.arange(5) * dt[i], com[i, :5], 1)[0] for i in range(len(dt))])
    heavy = [b for b in range(skel.nbody) if float(skel.mass[b]) > ic["min_mass"]]
    names = [skel.body_names[b] for b in heavy]
    if ic["bodies"]:
        names = [b for b in names if b in ic["bodies"]]
    pm = PM.param_map(
        skel,
        masses=names if ic["masses"] else False,
        com=names if ic["com"] else False,
        com_axes=ic["com_axes"],
        com_param=ic["com_param"],
        inertia=ic["inertia"],
        ntrial=batch.ntrial,
        ncontact=batch.ncontact if ic["estimate_ml"] else 0,
        nbasis=batch.nbasis if ic["estimate_ml"] else 0,
        mass_sd=cfg["priors"]["mass_sd"],
        com_sd=cfg["priors"]["com_sd"],
    )
    terms = []
    if w["com"] > 0:
        terms.append(L.CoMTrajectory(w["com"], w["sigma_com"], integrator=ic["integrator"]))
    comps = tuple(w["root_components"])
    if w["root"] > 0:
        terms.append(
            L.RootResidual(w["root"], w["sigma_force"], w["sigma_moment"], components=comps)
        )
    if w["angmom"] > 0:
        terms.append(
            L.AngularMomentum(
                w["angmom"],
                w["sigma_angmom"],
                flight_only=ic["angmom_phases"] == "flight",
                margin=_angmom_margin(cfg),
                window=ic["angmom_window"],
            )
        )
    if ic["estimate_ml"] and w["smooth"] > 0:
        terms.append(L.Smoothness(w["smooth"], w["sigma_smooth"]))
    if w["prior"] > 0:
        terms.append(L.Prior(w["prior"]))
    loss = L.Loss(tuple(terms))
    theta0 = pm.init(skel, jnp.asarray(c0), jnp.asarray(v0))
    oc = cfg["optimiser"]
    opt = (
        LevenbergMarquardt()
        if oc["name"] == "lm"
        else AdamLBFGS(adam_steps=min(100, oc["steps"] // 2), learning_rate=oc["learning_rate"])
    )
    # with reweighting, the first pass only has to find the residual scales
    first_steps = min(oc["steps"], 10) if ic["reweight"] else oc["steps"]
    sol = fit(
        pm,
        loss,
        batch,
        opt,
        skeleton=skel,
        theta0=theta0,
        max_steps=first_steps,
        tol=oc["tol"],
        progress=progress,
        throw=False,
    )
    say(f"segments: {sol.status} after {sol.steps} steps ({sol.wall_time:.1f} s): {sol.message}")
    if ic["reweight"] and sol.uncertainty is not None and sol.status != "diverged":
        # feasible generalised least squares: scale each data term's SD by its measured
        # residual SD and correlation time (effective sample size; AR(1) prewhitening was
        # tried and amplifies the systematic high-frequency errors of filtered data), then
        # refit, so that the terms and the priors get the weights the data support
        ts = sol.uncertainty.term_scale
        new = []
        for t in loss.terms:
            c = ts.get(t.name)
            if c is None:
                new.append(t)
                continue
            f = math.sqrt(max(c["variance"] * c["tau"], 1e-12))
            new.append(t.rescaled(f))
            say(
                f"segments: {t.name} SD scaled by {f:.2f} (residual variance "
                f"{c['variance']:.3g}, correlation time {c['tau']:.1f} frames)"
            )
        first = sol
        loss = L.Loss(tuple(new))
        sol = fit(
            pm,
            loss,
            batch,
            opt,
            skeleton=skel,
            theta0=first.theta,
            max_steps=oc["steps"],
            tol=oc["tol"],
            progress=progress,
            throw=False,
        )
        sol = eqx_replace_history(sol, first)
        say(f"segments (reweighted): {sol.status} after {sol.steps} steps ({sol.wall_time:.1f} s)")
    if (
        ic["estimate_ml"]
        and ic["ml_refine"]
        and sol.uncertainty is not None
        and sol.status != "diverged"
    ):
        sol = _refine_ml(cfg, sol, pm, loss, batch, say, progress, opt, trials, skel)
        if ic["ml_se_check"] != "none" and sol.uncertainty.ml_total_se is not None:
            sol = _check_axis(cfg, sol, pm, loss, batch, say, progress, opt, trials, skel)
    return sol, pm, loss, batch, theta0


def _angmom_margin(cfg) -> float:
    """The angular-momentum term's margin around contact [s]: cutoff periods x 1 / cutoff."""
    fc = cfg["preprocess"]["cutoff"]
    return cfg["identify"]["angmom_margin"] / fc if fc > 0 else 0.0


_CHECK_MIN_FRAMES = 20  # frames in contact that a zone of the SE check needs for a ratio


def _check_axis(cfg, sol, pm, loss, batch, say, progress, opt, trials, base_skel):
    """Calibrate the ML force's SE on the measured horizontal component (the other axis).

    The other horizontal component of the ground reaction is measured; estimating it the
    same way as the ML force (segments fixed, same GLS, its own smoothing by evidence) and
    comparing with its measurement shows how far the SEs of such an estimate fall short of
    its actual errors on these data: the systematic errors of real recordings (soft tissue,
    marker placement, force-plate offsets) are not in the noise model. Per trial, the ratio
    ``r = RMS(error / SE)`` over the frames in contact, once for the frames within
    ``identify.knot_refine`` of a contact change (where smoothing a transient biases the
    estimate) and once for the rest; with ``identify.ml_se_check = "scale"``, the ML force's
    SE is scaled by ``max(r, 1)`` of its zone, and the trial's parameter covariance by the
    square of the larger factor. The check's force is compared with its measurement, noise
    included, so the ratio errs on the high side.
    """
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    from .identification import losses as L

    ml = cfg["identify"]["ml_axis"]
    if ml == 2:
        say("ML force SE check: skipped (the estimated axis is the vertical one)")
        return sol
    ax = 1 - ml
    name = "xyz"[ax]
    # the same batch but for the axis (an array: the programs compiled for the ML force run)
    batch_c = dataclasses.replace(
        batch, ml_axis=jnp.full_like(batch.ml_axis, ax), smooth_scale=None
    )
    # the check's spline coefficients start at zero (not at the ML force's)
    tr0 = sol.theta["trial"]
    th0 = {"body": sol.theta["body"], "trial": {**tr0, "ml": np.zeros_like(tr0["ml"])}}
    sol0 = eqx.tree_at(lambda s: s.theta, sol, th0)
    quiet = lambda m: say(f"SE check ({name}): {m}")  # noqa: E731
    sol_c = _refine_ml(cfg, sol0, pm, loss, batch_c, quiet, progress, opt, trials, base_skel)
    se_c = sol_c.uncertainty.ml_total_se
    if se_c is None or sol_c is sol0:
        say(f"ML force SE check: the {name} re-estimate failed; SEs left as they are")
        return sol
    tp = sol_c.trial_params
    f_c = np.asarray(jax.vmap(L.total_forces)(batch_c, tp))[..., ax].sum(-1)
    meas = np.asarray(batch.force)[..., ax].sum(-1)
    hw = cfg["identify"]["knot_refine"]
    rows, factor = [], np.ones(np.shape(se_c)[:2])
    for k, tr in enumerate(trials):
        n = len(tr["time"])
        s_k = np.asarray(se_c[k, :n])
        on = s_k > 0
        if on.any() and not np.any(np.abs(meas[k, :n][on]) > 0):
            say(f"ML force SE check: trial {tr['name']} has no measured {name} force; not checked")
            on = np.zeros_like(on)
        err = f_c[k, :n] - meas[k, :n]
        z = np.where(on, err / np.where(on, s_k, 1.0), 0.0)
        near = L.near_contact_change(tr, tr["time"], hw)
        row = {
            "trial": tr["name"],
            "rms_N": _rms(err[on]) if on.any() else None,
            "se_rms_N": _rms(s_k[on]) if on.any() else None,
            "ratio": _rms(z[on]) if on.any() else None,
            "within_2se": float(np.mean(np.abs(z[on]) <= 2)) if on.any() else None,
        }
        # one ratio for the frames near contact changes, one for the rest, where each has
        # enough frames in contact (else the trial's)
        r_all = row["ratio"] if row["ratio"] is not None else 1.0
        zones = {}
        for label, m in (("steady", ~near), ("transition", near)):
            sel = on & m
            zones[label] = _rms(z[sel]) if sel.sum() >= _CHECK_MIN_FRAMES else r_all
            factor[k, :n][m] = max(zones[label], 1.0)
        row["ratio_steady"], row["ratio_transition"] = zones["steady"], zones["transition"]
        rows.append(row)
    say(
        f"ML force SE check on the measured {name} force: RMS error / SE per trial "
        "(steady / near contact changes) "
        + ", ".join(f"{r['ratio_steady']:.2f}/{r['ratio_transition']:.2f}" for r in rows)
    )
    unc = sol.uncertainty
    check = {"axis": ax, "trials": rows, "applied": cfg["identify"]["ml_se_check"] == "scale"}
    if check["applied"]:
        # the parameters' covariance takes the larger of a trial's two factors
        f_cov = factor.max(axis=1)[:, None, None]
        unc = dataclasses.replace(
            unc,
            ml_se=np.asarray(unc.ml_se) * factor[:, :, None],
            ml_total_se=np.asarray(unc.ml_total_se) * factor,
            trial_cov=None if unc.trial_cov is None else np.asarray(unc.trial_cov) * f_cov**2,
            ml_se_factor=factor,
        )
        check["factor"] = [
            {"steady": max(r["ratio_steady"], 1.0), "transition": max(r["ratio_transition"], 1.0)}
            for r in rows
        ]
    unc = dataclasses.replace(unc, ml_se_check=check)
    return eqx.tree_at(lambda s: s.uncertainty, sol, unc)


def _refine_ml(cfg, sol, pm, loss, batch, say, progress, opt, trials, base_skel):
    """Re-estimate the per-trial parameters (ML force, initial CoM state), segments fixed.

    Generalised least squares: each data term is prewhitened by an AR(p) model of the first
    fit's residuals, per residual column (``identify.ml_ar_window`` x the first trial's frame
    rate lags; AR(1) with a window of 0). The segment parameters cannot absorb systematic
    errors here. The root residuals of filtered, twice-differentiated kinematics carry most
    of their noise just below the low-pass cutoff; an AR(1) model, fitted to their strong
    lag-1 correlation, would weight exactly that band the most. With
    ``identify.ml_smooth_evidence``, each trial's spline smoothing is then scaled by maximum
    marginal likelihood (:func:`~jaxbio.identification.evidence.smoothing_evidence`) and the
    GLS solved again; the scales are reported as ``term_scale.smoothness.evidence_scale``
    (and ``evidence_scale_transition`` for the knots near contact changes, with
    ``identify.ml_smooth_transitions``). With ``identify.ml_se_segments``, the SE of the
    re-estimate includes the uncertainty of the segment parameters it holds fixed
    (:func:`~jaxbio.identification.uncertainty.two_step_trial_cov`).
    """
    import equinox as eqx

    from .identification import losses as L
    from .identification import params as PM
    from .identification.fit import fit

    ts = sol.uncertainty.term_scale
    skel = sol.skeleton
    pm_b = PM.param_map(
        skel, masses=False, com=False, ntrial=pm.ntrial, ncontact=pm.ncontact, nbasis=pm.nbasis
    )
    window = cfg["identify"]["ml_ar_window"]
    dt = float(np.asarray(batch.dt).reshape(-1)[0])
    order = 0
    if window > 0:
        lags = min((len(c["acf"][0]) - 1 for c in ts.values() if c.get("acf")), default=0)
        order = int(min(max(1, round(window / dt)), lags))
        if order:
            say(f"ML force (GLS): AR({order}) prewhitening ({order * dt:.3f} s of lags)")

    def whitening(c):
        if order:
            return L.ar_whitening(np.asarray(c["acf"]), order)
        return float(np.clip(c["rho"], 0.0, 0.999))

    terms = []
    for t in loss.terms:
        c = ts.get(t.name)
        # the flight-only angular momentum does not depend on the ML force
        if c and t.sd_fields and not getattr(t, "flight_only", False):
            terms.append(t.rescaled(math.sqrt(max(c["variance"], 1e-12)), whitening(c)))
        elif isinstance(t, L.Smoothness):
            terms.append(t)
    loss_b = L.Loss(tuple(terms))
    th = {"body": {}, "trial": sol.theta["trial"]}
    sol_b = fit(
        pm_b,
        loss_b,
        batch,
        opt,
        skeleton=skel,
        theta0=th,
        max_steps=cfg["optimiser"]["steps"],
        tol=cfg["optimiser"]["tol"],
        progress=progress,
        throw=False,
    )
    say(
        f"ML force (GLS, segments fixed): {sol_b.status} after {sol_b.steps} steps "
        f"({sol_b.wall_time:.1f} s)"
    )
    if sol_b.status == "diverged":
        return sol
    scales = None
    if cfg["identify"]["ml_smooth_evidence"]:
        from .identification.evidence import select_smoothing

        hw = cfg["identify"]["knot_refine"]
        groups = np.zeros((batch.ntrial, max(batch.nbasis - 2, 0)), int)
        if cfg["identify"]["ml_smooth_transitions"] and hw > 0:
            groups = L.transition_knots(trials, batch.basis, hw)
        best, _ = select_smoothing(pm_b, loss_b, batch, sol_b.theta, skeleton=skel, groups=groups)
        scales = {"evidence_scale": [float(x) for x in best[:, 0]]}
        row_scale = np.take_along_axis(best, groups, axis=1)
        if best.shape[1] == 1:
            say(
                "ML force: smoothing scaled by evidence per trial: "
                + ", ".join(f"{x:.3g}" for x in best[:, 0])
            )
        else:
            # the knots within knot_refine of a contact change have a scale of their own
            has = [bool(np.any(g == 1)) for g in groups]
            scales["evidence_scale_transition"] = [
                float(x) if h else None for x, h in zip(best[:, 1], has, strict=True)
            ]
            say(
                "ML force: smoothing scaled by evidence per trial (steady / near contact "
                "changes): "
                + ", ".join(
                    f"{x:.3g}/{y:.3g}" if h else f"{x:.3g}"
                    for (x, y), h in zip(best, has, strict=True)
                )
            )
        batch_e = eqx.tree_at(
            lambda b: b.smooth_scale,
            batch,
            np.asarray(row_scale, np.asarray(batch.dt).dtype),
            is_leaf=lambda x: x is None,
        )
        sol_e = fit(
            pm_b,
            loss_b,
            batch_e,
            opt,
            skeleton=skel,
            theta0=sol_b.theta,
            max_steps=cfg["optimiser"]["steps"],
            tol=cfg["optimiser"]["tol"],
            progress=progress,
            throw=False,
        )
        say(f"ML force (evidence smoothing): {sol_e.status} after {sol_e.steps} steps")
        if sol_e.status != "diverged":
            sol_b, batch = sol_e, batch_e
        else:
            scales = None
    merged = {"body": sol.theta["body"], "trial": sol_b.theta["trial"]}
    unc = sol.uncertainty
    if sol_b.uncertainty is not None:
        trial_cov = sol_b.uncertainty.trial_cov
        ml_se, ml_total_se = sol_b.uncertainty.ml_se, sol_b.uncertainty.ml_total_se
        cov_g = sol.uncertainty.global_cov
        if (
            cfg["identify"]["ml_se_segments"]
            and cov_g is not None
            and cov_g.size
            and np.all(np.isfinite(cov_g))
            and trial_cov is not None
        ):
            from .identification.uncertainty import ml_force_se, two_step_trial_cov

            trial_cov = trial_cov + two_step_trial_cov(
                pm, loss_b, batch, merged, cov_g, skeleton=base_skel
            )
            ml_se, ml_total_se = ml_force_se(merged["trial"], batch, trial_cov)
            say(
                "ML force: SE with the segment parameters' uncertainty "
                f"{_rms(sol_b.uncertainty.ml_total_se):.2f} -> {_rms(ml_total_se):.2f} N RMS"
            )
        unc = dataclasses.replace(unc, ml_se=ml_se, ml_total_se=ml_total_se, trial_cov=trial_cov)
    if scales is not None:
        ts_out = {**unc.term_scale, "smoothness": scales}
        unc = dataclasses.replace(unc, term_scale=ts_out)
    return eqx.tree_at(
        lambda s: (s.theta, s.trial_params, s.uncertainty),
        sol,
        (merged, sol_b.trial_params, unc),
        is_leaf=lambda x: x is None,
    )


def eqx_replace_history(sol, first):
    """``sol`` with the loss history of both passes (first pass first) and their total time."""
    import equinox as eqx

    hist = np.concatenate([first.loss_history, sol.loss_history])
    return eqx.tree_at(lambda s: s.loss_history, sol, hist)


def _rms(x, axis=None):
    return float(np.sqrt(np.mean(np.square(x), axis=axis)))


def _diagnostics(skel0, sol, pm, loss, batch, theta0):
    """Root residual RMS and CoM trajectories before/after, ML force estimate."""
    import jax

    from .identification import losses as L

    def per(skel, theta):
        tp = pm.trial_params(theta)

        def one(tpk, bk):
            f = L.total_forces(bk, tpk)
            res = jax.vmap(lambda mo, fo, p, m: L.momentum_residual(skel, mo, fo, p, m))(
                bk.motion, f, bk.cop, bk.moment
            )
            _, ck = L.segment_com(skel, bk.motion)
            cf = L.force_com(skel, bk, tpk)
            return res, ck, cf, f

        return jax.vmap(one)(tp, batch)

    s0 = pm.to_skeleton(theta0, skel0)
    before = [np.asarray(x) for x in jax.jit(per)(s0, theta0)]
    after = [np.asarray(x) for x in jax.jit(per)(sol.skeleton, sol.theta)]
    return before, after


def run(cfg: dict, out: Path, *, base_dir: Path, say=print, progress: bool = True) -> dict:
    """Run the identification pipeline of ``cfg`` and write its outputs into ``out``.

    Args:
        cfg: validated configuration (:func:`load_config`).
        out: existing (empty) folder for the outputs.
        base_dir: folder that relative paths of ``cfg`` start from.
        say: progress messages.
        progress: progress bars of the optimisers.

    Returns:
        The summary dict (also written as ``summary.json``).
    """
    import jax

    if cfg["precision"] == "float64":
        jax.config.update("jax_enable_x64", True)
    t_start = time.time()
    base, info, model_path = _load_model(cfg, base_dir)
    unknown = [b for b in cfg["identify"]["bodies"] if b not in base.body_names]
    if unknown:
        raise ConfigError(
            [
                f"identify.bodies: no body named {', '.join(map(repr, unknown))} in the model "
                f"(its bodies: {', '.join(base.body_names)})"
            ],
            "config",
        )
    summary = {
        "config": cfg,
        "model": str(model_path) if model_path is not None else "template: whole_body_model",
    }
    truth = None
    if cfg["synthetic"]["enabled"]:
        truth, trials = synthetic_data(cfg, base, say)
        if cfg["synthetic"]["generator"] == "mjx":
            summary["mjx_simulation"] = [{"trial": t["name"], **t["mjx"]} for t in trials]
    else:
        trials = opensim_trials(cfg, base, info, base_dir, say, ik_out=Path(out) / "ik.mot")
    skel = base
    kin_sol = q_init = None
    use_markers = all("markers" in t for t in trials)
    if (
        cfg["kinematics"]["joint_centres"]
        and use_markers
        and not (cfg["synthetic"]["enabled"] and cfg["synthetic"]["use_true_kinematics"])
    ):
        kin_sol, kin_pm, q_init = calibrate_joint_centres(cfg, base, trials, say, progress)
        if kin_sol.status != "diverged":
            skel = kin_sol.skeleton
    true_kin = cfg["synthetic"]["enabled"] and cfg["synthetic"]["use_true_kinematics"]
    if true_kin:
        # the generator's coordinates describe the truth's kinematic geometry: use its joint
        # centres and markers, with the table CoMs kept at the same anatomical place
        import equinox as eqx
        import jax.numpy as jnp

        shift = np.asarray(truth.skeleton.com) - np.asarray(truth.com_ref)
        skel = eqx.tree_at(
            lambda s: (s.body_pos, s.marker_pos, s.com),
            base,
            (
                truth.skeleton.body_pos,
                truth.skeleton.marker_pos,
                jnp.asarray(np.asarray(base.com) + shift, base.dtype),
            ),
        )
        from .identification.params import with_hinge_axes

        skel = with_hinge_axes(skel, truth.axis)
        say("kinematics: the generator's coordinates with the true joint centres (check mode)")
    if cfg["synthetic"]["enabled"]:
        trials = prepare_kinematics(cfg, skel, trials, say, q_init)
    dyn, pm, loss, batch, theta0 = identify_segments(cfg, skel, trials, say, progress)
    before, after = _diagnostics(skel, dyn, pm, loss, batch, theta0)
    summary.update(
        _summarise(cfg, base, skel, truth, kin_sol, dyn, pm, batch, trials, before, after)
    )
    wb_frames = None
    if pm.changes_kinematics or dyn.status == "diverged":
        say("whole body: not evaluated (the segment fit diverged or changed the kinematics)")
    else:
        t0 = time.time()
        summary["whole_body"], wb_frames = _whole_body_report(
            cfg, base, skel, truth, kin_sol, dyn, pm, batch, trials
        )
        wb = summary["whole_body"]["all"]
        summary.setdefault("flags", []).extend(summary["whole_body"]["flags"])
        say(
            f"whole body: CoM moved {wb['com_change_mm']:.1f} mm RMS from the tables'"
            + (
                f", error vs truth {wb['com_error_mm']['tables']:.1f} -> "
                f"{wb['com_error_mm']['identified']:.1f} mm"
                if "com_error_mm" in wb
                else ""
            )
            + f" ({time.time() - t0:.1f} s)"
        )
    summary["elapsed_s"] = time.time() - t_start
    _write_outputs(
        cfg, out, model_path, dyn, pm, summary, trials, batch, before, after, kin_sol, wb_frames
    )
    say(f"outputs written to {out} ({summary['elapsed_s']:.1f} s)")
    return summary


def opensim_trials(cfg, base, info, base_dir: Path, say, ik_out: Path | None = None):
    """Trials (q, qd, qdd, contact loads) of an OpenSim recording (``[opensim]`` table).

    With ``opensim.ik_setup``, the coordinates come from :func:`ik_from_markers`, written to
    ``ik_out`` (a temporary file if None).
    """
    from . import opensim_id as oid

    oc = cfg["opensim"]
    if info is None:
        raise ConfigError(["opensim.enabled needs model.source = 'osim'"], "config")
    xml = (base_dir / oc["external_loads"]).resolve()
    tmp = None
    if oc["ik_setup"]:
        if ik_out is None:
            tmp = tempfile.TemporaryDirectory()
            ik_out = Path(tmp.name) / "ik.mot"
        mot = Path(ik_out)
        ik_from_markers(base, info, oc, base_dir, mot, say)
    else:
        if not oc["coordinates"]:
            raise ConfigError(["opensim: give `coordinates` (.mot) or `ik_setup`"], "config")
        mot = (base_dir / oc["coordinates"]).resolve()
    try:
        inputs = oid.load_id_inputs((base, info), str(mot), str(xml))
    finally:
        if tmp is not None:
            tmp.cleanup()
    rng = (
        oc["start"] if oc["start"] is not None else -math.inf,
        oc["end"] if oc["end"] is not None else math.inf,
    )
    # unfiltered coordinates at the file's rows; filtering and derivatives below are the same
    # as for synthetic data, and the same low-pass is applied to the forces
    q, _, _, times = oid.preprocess((base, info), inputs, cutoff_hz=None, time_range=rng)
    loads = oid.external_loads((base, info), inputs, times, q)
    fc = cfg["preprocess"]["cutoff"]
    # loads recorded faster than the frames: low-pass them at their own rate before they are
    # sampled at the frames (the cutoff, or 0.8 of the frames' Nyquist frequency without one),
    # so that impacts and plate noise do not alias into the CoM integral
    filtered = _antialiased_inputs(inputs, times, fc, say)
    loads_f = loads if filtered is None else oid.external_loads((base, info), filtered, times, q)
    cb = [base.body_index(b) for b in cfg["model"]["contact_bodies"]]
    C = len(cb)
    T = len(times)
    force = np.zeros((T, C, 3))
    cop = np.zeros((T, C, 3))
    moment = np.zeros((T, C, 3))
    force_f = np.zeros((T, C, 3))
    moment_f = np.zeros((T, C, 3))
    lb = list(loads.body)
    for c, b in enumerate(cb):
        ks = [k for k, bb in enumerate(lb) if bb == b]
        if not ks:
            raise ValueError(f"no external load acts on contact body '{base.body_names[b]}'")
        # one resultant per contact: moments of all its loads about their points, then a CoP on
        # the floor plane through the first load's points (the sampled, unfiltered points)
        p0 = np.asarray(loads.point)[:, ks][:, 0]
        cop[:, c] = p0
        for ld, fo, mo in ((loads, force, moment), (loads_f, force_f, moment_f)):
            Fk = np.asarray(ld.force)[:, ks]
            Mo = (np.cross(np.asarray(ld.point)[:, ks], Fk) + np.asarray(ld.moment)[:, ks]).sum(1)
            fo[:, c] = Fk.sum(1)
            mo[:, c] = Mo - np.cross(p0, fo[:, c])
    contact = (force[..., 2] > 20.0).astype(float)
    from .identification import preprocess as pre

    # the file's times are rounded (60 Hz written with 3 decimals): use the mean interval
    dt_mean = (times[-1] - times[0]) / (T - 1)
    if np.max(np.abs(np.diff(times) - dt_mean)) > 0.1 * dt_mean:
        raise ValueError(f"{mot.name}: rows are not uniformly spaced in time")
    times = times[0] + dt_mean * np.arange(T)
    rate = 1.0 / dt_mean
    raw_force = force.copy()
    if fc > 0:
        q = pre.filter_q(base, q, rate, fc)
    if filtered is not None:
        force, moment = force_f, moment_f
    elif fc > 0:
        force, moment = _filter_loads(force, cop, moment, rate, fc)
    qd, qdd = pre.differentiate(base, q, rate)
    # spans where a foot stands off the plates: the CoM cannot be integrated from such loads
    flag, short = unmeasured_support(base, q, rate, force)
    spans = _runs(~flag)
    if flag.any():
        gone = ", ".join(f"{times[a]:.2f}-{times[b - 1]:.2f} s" for a, b in _runs(flag))
        msg = (
            f"{mot.name} + {xml.name}: at {gone} the kinematics need up to "
            f"{short[flag].max():.2f} body weights more vertical support than the external "
            "loads measure (a foot off the force plates?)"
        )
        mode = oc["unmeasured_support"]
        if mode == "error":
            raise ValueError(
                f"{msg}; set opensim.start/end to a span with complete ground reactions, or "
                "opensim.unmeasured_support = 'drop'"
            )
        if mode == "drop":
            say(f"opensim: {msg}: those frames are left out")
        else:
            say(f"opensim: {msg}: kept (opensim.unmeasured_support = 'keep')")
            spans = [(0, T)]
    seg = oc["segments"]
    n = T if seg <= 0 else max(int(round(seg / (times[1] - times[0]))), 8)
    search = int(round(min(0.25, seg / 4) * rate)) if oc["split_in_flight"] and seg > 0 else 0
    free = ~(contact > 0).any(axis=1)
    trials = []
    for s0, s1 in spans:
        if s1 - s0 < 8:
            continue
        bounds = split_points(s0, s1, n, free, search)
        if bounds[0] > s0 or bounds[-1] < s1:
            say(
                f"opensim: {times[s0]:.3f}-{times[s1 - 1]:.3f} s split at flight phases; "
                f"left out: {bounds[0] - s0} frame(s) before the first flight and "
                f"{s1 - bounds[-1]} after the last"
            )
        for a, b in zip(bounds[:-1], bounds[1:], strict=True):
            sl = slice(a, b)
            trials.append(
                {
                    "time": times[sl] - times[sl][0],
                    "q": q[sl],
                    "qd": qd[sl],
                    "qdd": qdd[sl],
                    "force": force[sl],
                    "cop": cop[sl],
                    "moment": moment[sl],
                    "contact": contact[sl],
                    "measured_force": force[sl].copy(),
                    "measured_force_raw": raw_force[sl],
                    "name": f"{mot.stem}[{times[sl][0]:.2f}s]",
                }
            )
    if not trials:
        raise ValueError(
            f"{mot.name} + {xml.name}: no span of 8 frames or more with complete ground reactions"
        )
    used = sum(len(t["time"]) for t in trials)
    say(f"opensim: {len(trials)} trial(s), {used} of {T} frames from {mot.name} and {xml.name}")
    return trials


def ik_from_markers(base, info, oc, base_dir: Path, out_mot: Path, say, stride: int = 10):
    """Coordinates of an OpenSim trial by jaxbio's IK, written to ``out_mot``.

    The IK setup ``oc["ik_setup"]`` gives the marker file (or ``oc["markers"]``) and the
    tasks. With ``oc["register_markers"]``, the model's tracked markers are first placed on
    their segments from the trial itself: their offsets are free (Gaussian prior of SD
    ``oc["marker_sd"]``) and fitted to every ``stride``-th frame by variable projection over
    the per-frame poses, as OpenSim's marker placement does on a static trial; the IK then
    runs on the registered model. Returns ``(marker RMS before, after)`` [m].
    """
    from .cli_ik import coordinate_table, ik_problem, solve_ik_problem, write_coordinates
    from .identification.registration import register_markers
    from .inverse_kinematics import _as_mask
    from .io.opensim_files import read_trc
    from .io.opensim_setup import read_ik_setup

    setup = (base_dir / oc["ik_setup"]).resolve()
    if not setup.is_file():
        raise FileNotFoundError(f"opensim.ik_setup: file not found: '{setup}'")
    st = read_ik_setup(setup)
    trc = (base_dir / oc["markers"]).resolve() if oc["markers"] else st.marker_file
    if trc is None or not Path(trc).is_file():
        raise FileNotFoundError(f"opensim: marker file not found: '{trc}'")
    trial = read_trc(trc)
    ctable = coordinate_table(st.tasks, st.coordinate_file)
    prob = ik_problem(base, info, trial, st.tasks, ctable, rows=np.arange(len(trial.time)))
    tracked = np.asarray(prob["weights"]) > 0

    def solve(skel):
        res = solve_ik_problem(skel, prob)
        e = np.asarray(res.marker_error)[:, tracked]
        return np.asarray(res.q), float(np.sqrt(np.nanmean(e**2)))

    t0 = time.time()
    q, rms0 = solve(base)
    say(f"opensim: IK of {Path(trc).name} ({len(q)} frames): marker RMS {1e3 * rms0:.1f} mm")
    rms1 = rms0
    if oc["register_markers"]:
        if prob["expand"] is not None:
            say(
                "opensim: the model couples coordinates; the registration's poses do not hold "
                "the couplings (the IK after it does)"
            )
        # the poses of the registration keep the IK's locked coordinates where they are
        locked = tuple(int(i) for i in np.nonzero(_as_mask(base, prob["locked"], "locked"))[0])
        skel_r, sol = register_markers(
            base,
            prob["targets"],
            q,
            tracked=tracked,
            locked=locked,
            rate=1.0 / float(np.mean(np.diff(prob["time"]))),
            stride=stride,
            marker_sd=oc["marker_sd"],
        )
        moved = np.linalg.norm(np.asarray(sol.theta["body"]["marker"]) * 0.01, axis=1)
        q, rms1 = solve(skel_r)
        say(
            f"opensim: {int(tracked.sum())} markers registered on "
            f"{len(range(0, len(q), stride))} frames (moved by a median "
            f"{1e3 * np.median(moved):.0f} mm, at most {1e3 * moved.max():.0f} mm); IK marker "
            f"RMS {1e3 * rms0:.1f} -> {1e3 * rms1:.1f} mm ({time.time() - t0:.0f} s)"
        )
    write_coordinates(out_mot, info, prob["time"], q)
    return rms0, rms1


def _antialiased_inputs(inputs, times, cutoff: float, say):
    """``inputs`` with its external loads low-passed at their own sample rate, or None.

    Only when the loads are sampled more than 1.5 times faster than the frames ``times``:
    then the force and its moment about the origin of each series are low-passed at
    ``cutoff`` (or, with none, at 0.8 of the frames' Nyquist frequency) and the torque is
    recomputed about the unfiltered point, so that the filtered wrench is represented exactly
    wherever the point is sampled. A series whose force or point is expressed in a body (its
    pose is known only at the frames) is left as it is, with a message.
    """
    from .identification import preprocess as pre

    lt = inputs.load_time
    if lt is None or len(lt) < 16 or len(times) < 2 or not inputs.load_series:
        return None
    dt_load = (lt[-1] - lt[0]) / (len(lt) - 1)
    dt_frame = (times[-1] - times[0]) / (len(times) - 1)
    if not dt_load > 0 or dt_frame < 1.5 * dt_load:
        return None
    if np.max(np.abs(np.diff(lt) - dt_load)) > 0.1 * dt_load:
        say("opensim: external-load rows are not uniformly spaced: sampled without a low-pass")
        return None
    rate = 1.0 / dt_load
    fc = cutoff if cutoff > 0 else 0.8 * 0.5 / dt_frame
    series = []
    for s in inputs.load_series:
        if s.force_expressed_in != s.point_expressed_in or s.force_expressed_in != "ground":
            say(f"opensim: load '{s.name}' is expressed in a body: sampled without a low-pass")
            series.append(s)
            continue
        mo = np.cross(s.point, s.force) + s.torque
        f = pre.lowpass(s.force, rate, fc)
        mo = pre.lowpass(mo, rate, fc)
        series.append(s._replace(force=f, torque=mo - np.cross(s.point, f)))
    say(
        f"opensim: external loads at {rate:.0f} Hz low-passed at {fc:.1f} Hz before they are "
        f"sampled at the {1.0 / dt_frame:.0f} Hz frames"
    )
    return dataclasses.replace(inputs, load_series=tuple(series))


def unmeasured_support(skel, q, rate, force, *, deficit=0.5, min_duration=0.1):
    """Frames where the body is supported by something the external loads do not measure.

    The vertical force the kinematics require, m (a_z - g_z) from the whole-body CoM
    acceleration, is compared with the measured total vertical force: where the measured force
    falls short by more than ``deficit`` body weights for at least ``min_duration`` seconds, a
    foot stands off the force plates (or a plate is missing from the loads). Flight (a_z = g)
    needs no support and is never flagged; impact peaks the filtered kinematics miss give
    measured > required and are not flagged either.

    Args:
        skel: the model.
        q: its coordinates (T, nq), filtered.
        rate: frame rate [Hz].
        force: measured contact forces (T, C, 3) in the model's world frame [N].
        deficit: shortfall that counts [body weights].
        min_duration: shortest run of such frames that counts [s]; flagged runs are widened by
            half of it on either side.

    Returns:
        (flag (T,) bool, shortfall (T,) in body weights).
    """
    import jax

    from .kinematics import center_of_mass

    g = np.asarray(skel.gravity, float)
    gn = float(np.linalg.norm(g))
    up = -g / gn
    m = float(np.sum(np.asarray(skel.mass)))
    com = np.asarray(jax.jit(jax.vmap(lambda qq: center_of_mass(skel, qq)[1]))(q), float)
    a = np.gradient(np.gradient(com, axis=0), axis=0) * rate**2
    need = m * (a - g) @ up
    got = np.asarray(force, float).sum(1) @ up
    short = (need - got) / (m * gn)
    bad = short > deficit
    # keep only runs of at least min_duration, then widen them by half of it (the ramps)
    n = max(int(round(min_duration * rate)), 1)
    flag = np.zeros_like(bad)
    for a, b in _runs(bad):
        if b - a >= n:
            flag[max(a - n // 2, 0) : b + n // 2] = True
    return flag, short


def split_points(s0: int, s1: int, n: int, free, search: int) -> list[int]:
    """Trial boundaries for frames ``s0:s1``, about every ``n`` frames.

    With ``search > 0``, each boundary (the span's ends included) moves to the middle of the
    run of ``free`` frames (flight: no contact loaded) nearest to it within ``search``
    frames, where there is one; the span's ends move only inwards. Boundaries closer than 8
    frames are merged. Returns the increasing boundary indices; trials are
    ``range(b[k], b[k + 1])``.
    """
    free = np.asarray(free, bool)
    nominal = [*range(s0, s1 - 7, n), s1]
    runs = [(a + s0, b + s0) for a, b in _runs(free[s0:s1])] if search > 0 else []
    out = []
    for p in nominal:
        best = p
        lo, hi = max(s0, p - search), min(s1, p + search)
        cands = [(a + b) // 2 for a, b in runs if a < hi and b > lo]
        cands = [min(max(c, lo), hi) for c in cands]
        if p == s1:
            # the end boundary is exclusive: the middle flight frame stays in the last trial
            cands = [min(c + 1, s1) for c in cands]
        if cands:
            best = min(cands, key=lambda c: (abs(c - p), c))
        out.append(best)
    kept = [out[0]]
    for b in out[1:-1]:
        if b - kept[-1] >= 8:
            kept.append(b)
    end = out[-1]
    while len(kept) > 1 and end - kept[-1] < 8:
        kept.pop()
    if end - kept[-1] < 8:  # the whole span is shorter than a trial after the moves
        return [s0, s1]
    return kept + [end]


def _runs(mask):
    """(start, stop) index pairs of the runs of True in a 1-D boolean array."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    d = np.diff(m.astype(int))
    return list(zip(np.flatnonzero(d == 1).tolist(), np.flatnonzero(d == -1).tolist(), strict=True))


def _summarise(cfg, base, skel_k, truth, kin_sol, dyn, pm, batch, trials, before, after):
    ml = cfg["identify"]["ml_axis"]
    res_b, ck_b, cf_b, f_b = before
    res_a, ck_a, cf_a, f_a = after
    valid = np.asarray(batch.valid) > 0
    out = {
        "segments": {
            "status": dyn.status,
            "steps": dyn.steps,
            "message": dyn.message,
            "wall_time_s": dyn.wall_time,
            "loss_history": dyn.loss_history.tolist(),
        },
        "root_residual_rms": {
            "before": {
                "force_N": _rms(res_b[valid][:, :3]),
                "moment_Nm": _rms(res_b[valid][:, 3:]),
            },
            "after": {"force_N": _rms(res_a[valid][:, :3]), "moment_Nm": _rms(res_a[valid][:, 3:])},
        },
        "com_trajectory_rms_m": {
            "before": [_rms((ck_b - cf_b)[valid][:, i]) for i in range(3)],
            "after": [_rms((ck_a - cf_a)[valid][:, i]) for i in range(3)],
        },
    }
    if kin_sol is not None:
        out["joint_centres"] = {
            "status": kin_sol.status,
            "steps": kin_sol.steps,
            "message": kin_sol.message,
            "wall_time_s": kin_sol.wall_time,
            "loss_history": kin_sol.loss_history.tolist(),
            "flags": kin_sol.uncertainty.flags if kin_sol.uncertainty else [],
        }
    unc = dyn.uncertainty
    if unc is not None:
        out["estimates"] = unc.table()
        out["flags"] = list(unc.flags) + _prior_conflicts(out["estimates"], skel_k)
        out["term_scale"] = unc.term_scale
        if unc.ml_se_check is not None:
            out["ml_se_check"] = unc.ml_se_check
    # ML force: estimate vs measured (or true)
    if cfg["identify"]["estimate_ml"]:
        rows = []
        pooled = {
            "est": [],
            "ref": [],
            "ref2": [],
            "inside": [],
            "inside2": [],
            "inside_unscaled": [],
            "kinematic": [],
        }
        for k, tr in enumerate(trials):
            n = len(tr["time"])
            est = f_a[k, :n, :, ml].sum(-1)
            # the kinematics-only reading: body mass times the ML acceleration of the CoM of
            # the starting model (the ML root-force residual before the fit, whose ML force is
            # zero), set to zero off contact
            on_floor = np.asarray(tr["contact"]).reshape(n, -1).any(-1)
            kinematic = np.where(on_floor, np.asarray(res_b[k, :n, ml]), 0.0)
            ref_key = (
                "true_force"
                if "true_force" in tr
                else ("measured_force" if "measured_force" in tr else None)
            )
            if ref_key is None:
                continue
            ref = np.asarray(tr[ref_key])[:, :, ml].sum(-1)
            pooled["est"].append(est)
            pooled["ref"].append(ref)
            pooled["kinematic"].append(kinematic)
            row = {"trial": tr["name"], **_error_stats(est, ref, ref_key)}
            tse = None if dyn.uncertainty is None else dyn.uncertainty.ml_total_se
            if tse is not None:
                s_k = np.asarray(tse[k, :n])
                row["se_rms_N"] = _rms(s_k)
                # frames where the reference lies inside the 2-SE band of the estimate
                # (only where the force is estimated at all: SE 0 off contact)
                on = s_k > 0
                row["within_2se"] = (
                    float(np.mean(np.abs(est - ref)[on] <= 2 * s_k[on])) if on.any() else None
                )
                pooled["inside"].append((np.abs(est - ref) <= 2 * s_k)[on])
                if on.any():
                    row["error_se_ratio"] = _rms(((est - ref) / np.where(on, s_k, 1.0))[on])
                    if unc.ml_se_factor is not None:
                        f_k = np.asarray(unc.ml_se_factor[k, :n])[on]
                        inside_u = np.abs(est - ref)[on] <= 2 * s_k[on] / f_k
                        row["within_2se_unscaled"] = float(np.mean(inside_u))
                        pooled["inside_unscaled"].append(inside_u)
            # the other reading of the reference: the true force in the analysis band
            # (synthetic), or the measured force before the low-pass (recorded)
            fc = cfg["preprocess"]["cutoff"]
            for key, label in (
                ("true_force_lowpass", f"true force, {fc:g} Hz low-pass"),
                ("measured_force_raw", "measured force, not low-passed"),
            ):
                if key in tr:
                    ref2 = np.asarray(tr[key])[:, :, ml].sum(-1)
                    pooled["ref2"].append((label, ref2))
                    row["also"] = _error_stats(est, ref2, label)
                    if tse is not None and on.any():
                        inside2 = (np.abs(est - ref2) <= 2 * s_k)[on]
                        row["also"]["within_2se"] = float(np.mean(inside2))
                        pooled["inside2"].append(inside2)
            rows.append(row)
        out["ml_force"] = rows
        if rows:
            out["ml_force_all"] = _pooled_ml(rows, pooled)
    if truth is not None:
        out["truth_errors"] = _truth_errors(base, skel_k, truth, dyn, pm, kin_sol, cfg)
    return out


def _error_stats(est, ref, reference: str) -> dict:
    """RMS of ``est - ref`` [N], the peak of ``|ref|`` and their ratio [%]."""
    rms, peak = _rms(est - ref), float(np.max(np.abs(ref)))
    return {
        "reference": reference,
        "rms_N": rms,
        "peak_N": peak,
        "rms_pct_of_peak": 100 * rms / max(peak, 1e-9),
    }


def _pooled_ml(rows, pooled) -> dict:
    """The ML-force error over the frames of all trials together (one RMS, one peak)."""
    est, ref = np.concatenate(pooled["est"]), np.concatenate(pooled["ref"])
    out = {"frames": int(est.size)}
    out.update(_error_stats(est, ref, rows[0]["reference"]))
    if pooled["inside"]:
        inside = np.concatenate(pooled["inside"])
        out["within_2se"] = float(np.mean(inside)) if inside.size else None
    if len(pooled["ref2"]) == len(pooled["est"]):
        ref2 = np.concatenate([r for _, r in pooled["ref2"]])
        out["also"] = _error_stats(est, ref2, pooled["ref2"][0][0])
        if pooled["inside2"]:
            out["also"]["within_2se"] = float(np.mean(np.concatenate(pooled["inside2"])))
    if pooled["inside_unscaled"]:
        out["within_2se_unscaled"] = float(np.mean(np.concatenate(pooled["inside_unscaled"])))
    # the same error of two readings without identification, for scale
    out["baselines"] = {
        "zero_N": _rms(ref),
        "kinematic_com_N": _rms(np.concatenate(pooled["kinematic"]) - ref),
    }
    return out


_PRIOR_LIMIT = 3.0  # prior SDs beyond which an estimate is flagged as contradicting the tables


def _prior_conflicts(estimates: list[dict], skel_prior, limit: float = _PRIOR_LIMIT) -> list[str]:
    """Flags for masses and CoM offsets more than ``limit`` prior SDs from their prior.

    The prior is the table value of ``skel_prior``; each row of ``estimates`` gains ``prior``
    and ``prior_z``. Such a move means the data contradict the tables by far more than
    subjects differ from them: usually a model or kinematic error the parameter absorbs.
    """
    names = list(skel_prior.body_names)
    mass = np.asarray(skel_prior.mass, float)
    com = np.asarray(skel_prior.com, float)
    flags = []
    for row in estimates:
        n = row["name"]
        prior = None
        if n.startswith("mass[") and n.endswith("]") and n[5:-1] in names:
            prior = mass[names.index(n[5:-1])]
        elif n.startswith("com[") and n[-2:] in (".x", ".y", ".z"):
            body = n[4:-3]
            if body in names:
                prior = com[names.index(body), "xyz".index(n[-1])]
        if prior is None or not (row.get("prior_sd") or 0) > 0:
            continue
        z = (row["value"] - prior) / row["prior_sd"]
        row["prior"], row["prior_z"] = float(prior), float(z)
        if abs(z) > limit:
            unit = "kg" if n.startswith("mass") else "m"
            flags.append(
                f"{n}: {row['value']:.4g} {unit} is {z:+.1f} prior SDs from the table value "
                f"{prior:.4g} {unit}: the data contradict the prior (check the model and the "
                "kinematics for an error this parameter absorbs)"
            )
    return flags


def _truth_errors(base, skel_k, truth, dyn, pm, kin_sol, cfg=None):
    """Errors of the estimates vs the synthetic truth, with SE coverage.

    Masses, CoMs in the reference (table) frame, joint centres.
    """
    names = list(base.body_names)
    unc = dyn.uncertainty
    se = {n: s for n, s in zip(unc.names, unc.se, strict=True)} if unc else {}
    mass_hat = np.asarray(dyn.skeleton.mass)
    # CoM in the table (reference) frame: the identified com is relative to the calibrated
    # body frame; add back the joint-centre shift of the body itself
    d_k = _joint_shift(base, truth, kin_sol, cfg)
    com_hat_ref = np.asarray(dyn.skeleton.com) + d_k  # R0 = identity for the shipped models
    mass = []
    for i, n in enumerate(names):
        e = mass_hat[i] - truth.mass[i]
        s = se.get(f"mass[{n}]", float("nan"))
        mass.append(
            {
                "body": n,
                "true": float(truth.mass[i]),
                "estimate": float(mass_hat[i]),
                "table": float(base.mass[i]),
                "error_pct": float(100 * e / truth.mass[i]),
                "se": float(s),
                "within_2se": bool(abs(e) <= 2 * s) if np.isfinite(s) else None,
            }
        )
    com = []
    for i, n in enumerate(names):
        e = com_hat_ref[i] - truth.com_ref[i]
        s = [se.get(f"com[{n}].{a}", float("nan")) for a in "xyz"]
        com.append(
            {
                "body": n,
                "error_mm": (1000 * e).tolist(),
                "se_mm": (1000 * np.asarray(s)).tolist(),
                "within_2se": [
                    bool(abs(e[j]) <= 2 * s[j]) if np.isfinite(s[j]) else None for j in range(3)
                ],
            }
        )
    out = {"mass": mass, "com": com}
    if kin_sol is not None:
        u = kin_sol.uncertainty
        jse = {n: s for n, s in zip(u.names, u.se, strict=True)} if u else {}
        flagged = set(u.flagged) if u else set()
        jc = []
        for i, n in enumerate(names):
            if base.parent[i] < 0:
                continue
            e = d_k[i] - truth.joint[i]
            s = [jse.get(f"joint[{n}].{a}", float("nan")) for a in "xyz"]
            fl = [f"joint[{n}].{a}" in flagged for a in "xyz"]
            ex = [abs(e[j]) for j in range(3) if not fl[j]]
            jc.append(
                {
                    "body": n,
                    "error_mm": (1000 * e).tolist(),
                    "se_mm": (1000 * np.asarray(s)).tolist(),
                    "within_2se": [
                        bool(abs(e[j]) <= 2 * s[j]) if np.isfinite(s[j]) else None for j in range(3)
                    ],
                    "flagged": fl,
                    "max_excited_error_mm": 1000 * max(ex) if ex else None,
                }
            )
        out["joint_centres"] = jc
    if truth.axis:
        out["joint_axes"] = _axis_errors(base, truth, kin_sol)
    heavy = [r for r in mass if r["true"] > 2.0]
    out["targets"] = {
        "mass_within_3pct_over_2kg": sum(abs(r["error_pct"]) <= 3 for r in heavy),
        "n_over_2kg": len(heavy),
        "com_max_error_mm": float(max(max(abs(x) for x in r["error_mm"]) for r in com)),
        "mass_coverage_2se": float(
            np.mean([r["within_2se"] for r in mass if r["within_2se"] is not None] or [np.nan])
        ),
        "com_coverage_2se": float(
            np.mean([w for r in com for w in r["within_2se"] if w is not None] or [np.nan])
        ),
    }
    if kin_sol is not None:
        out["targets"]["joint_max_excited_error_mm"] = float(
            max((r["max_excited_error_mm"] or 0.0) for r in out["joint_centres"])
        )
        cover = [w for r in out["joint_centres"] for w in r["within_2se"] if w is not None]
        out["targets"]["joint_coverage_2se"] = float(np.mean(cover)) if cover else None
    if out.get("joint_axes"):
        free = [r for r in out["joint_axes"] if r["free"]]
        if free:
            out["targets"]["axis_max_error_deg"] = max(r["error_deg"] for r in free)
    return out


def _joint_shift(base, truth, kin_sol, cfg=None) -> np.ndarray:
    """Shift of each body's frame from the tables' to the calibrated model's (nbody, 3) [m]."""
    d_k = np.zeros((base.nbody, 3))
    if kin_sol is not None:
        d_k[list(kin_sol_pm_bodies(kin_sol, base))] = (
            np.asarray(kin_sol.theta["body"]["joint"]) * 0.01
        )
    elif cfg is not None and cfg["synthetic"]["use_true_kinematics"]:
        d_k = np.asarray(truth.com_ref) - np.asarray(truth.skeleton.com)
    return d_k


def _whole_body_stats(d: dict) -> dict:
    """The whole-body figures of one set of frames (a trial, or all trials together).

    ``d`` holds arrays over the frames: ``ct``/``ch`` the tables' and the identified CoM
    (n, 3) [m], ``It``/``Ih`` their centroidal inertias (n, 3, 3), ``sd``/``sdI`` the prior
    SDs of the identified ones, and optionally ``se``/``seI`` their SEs, ``cg``/``Ig`` the
    truth's segments on the analysed kinematics and ``ctrue``/``Itrue`` the truth on the true
    motion.
    """
    iu = np.triu_indices(3)

    def fro(x):
        return np.linalg.norm(x, axis=(-2, -1))

    def mm(x):  # RMS over frames of a distance [mm]
        return 1000 * _rms(np.linalg.norm(x, axis=-1))

    def axes_mm(x):  # per axis, RMS over frames [mm]
        return [1000 * _rms(x[:, i]) for i in range(3)]

    def pct(a, b):  # RMS over frames of |a - b|_F / |b|_F [%]
        return 100 * _rms(fro(a - b) / fro(b))

    def within(err, se):  # fraction of frame components within 2 SE
        return float(np.mean(np.abs(err) <= 2 * se))

    shift = d["ch"] - d["ct"]
    out = {
        "com_change_mm": mm(shift),
        "com_change_mean_mm": (1000 * shift.mean(0)).tolist(),
        "com_prior_sd_mm": axes_mm(d["sd"]),
        "com_change_prior_z": [
            _rms(shift[:, i] / np.maximum(d["sd"][:, i], 1e-12)) for i in range(3)
        ],
        "inertia_change_pct": pct(d["Ih"], d["It"]),
        "inertia_prior_sd_pct": 100 * _rms(fro(d["sdI"]) / fro(d["It"])),
        "inertia_change_prior_z": _rms(fro(d["Ih"] - d["It"]) / np.maximum(fro(d["sdI"]), 1e-12)),
    }
    se = "se" in d
    if se:
        out["com_se_mm"] = axes_mm(d["se"])
        out["inertia_se_pct"] = 100 * _rms(fro(d["seI"]) / fro(d["Ih"]))
    if "cg" in d:
        out["com_error_segments_mm"] = {
            "tables": mm(d["ct"] - d["cg"]),
            "identified": mm(d["ch"] - d["cg"]),
            "identified_per_axis": axes_mm(d["ch"] - d["cg"]),
        }
        out["inertia_error_segments_pct"] = {
            "tables": pct(d["It"], d["Ig"]),
            "identified": pct(d["Ih"], d["Ig"]),
        }
        if se:
            out["com_within_2se"] = within(d["ch"] - d["cg"], d["se"])
    if "ctrue" in d:
        err = d["ch"] - d["ctrue"]
        out["com_error_mm"] = {
            "tables": mm(d["ct"] - d["ctrue"]),
            "identified": mm(err),
            "identified_per_axis": axes_mm(err),
            "identified_max": 1000 * float(np.max(np.linalg.norm(err, axis=-1))),
            "kinematics": mm(d["cg"] - d["ctrue"]),
        }
        out["inertia_error_pct"] = {
            "tables": pct(d["It"], d["Itrue"]),
            "identified": pct(d["Ih"], d["Itrue"]),
        }
        if se:
            out["com_error_mm"]["within_2se"] = within(err, d["se"])
            # the inertia's 6 distinct entries
            e_I = (d["Ih"] - d["Itrue"])[:, iu[0], iu[1]]
            out["inertia_error_pct"]["within_2se"] = within(e_I, d["seI"][:, iu[0], iu[1]])
    return out


def _whole_body_flags(a: dict) -> list[str]:
    """Flags for a whole-body CoM axis or centroidal inertia beyond ``_PRIOR_LIMIT`` prior SDs."""
    flags = [
        f"whole-body CoM: the identified model's lies {a['com_change_mean_mm'][i]:+.0f} mm "
        f"along {'xyz'[i]} from the tables' on average over the trials' postures, "
        f"{a['com_change_prior_z'][i]:.1f} prior SDs (SD {a['com_prior_sd_mm'][i]:.1f} mm):"
        " the data ask for a mass distribution that the tables' priors do not allow (check the "
        "model and the kinematics for an error that the masses absorb)"
        for i in range(3)
        if a["com_change_prior_z"][i] > _PRIOR_LIMIT
    ]
    if a["inertia_change_prior_z"] > _PRIOR_LIMIT:
        flags.append(
            f"whole-body inertia about the CoM: the identified model's differs from the tables' "
            f"by {a['inertia_change_pct']:.0f} % over the trials' postures, "
            f"{a['inertia_change_prior_z']:.1f} prior SDs (SD {a['inertia_prior_sd_pct']:.1f}"
            " %): more than the tables' priors allow (check the model and the kinematics)"
        )
    return flags


def _whole_body_report(cfg, base, skel_k, truth, kin_sol, dyn, pm, batch, trials):
    """The whole-body CoM and centroidal inertia over the trials' postures, per trial.

    What the data determine where the single masses are not (see
    :mod:`jaxbio.identification.whole_body`): the tables' and the identified model's values
    on the analysed kinematics, the identified values' SE and prior SD, and with a synthetic
    truth the errors of both, in total (against the truth's CoM on the true motion) and from
    the segment parameters alone (against the truth's masses, CoMs and inertias on the
    calibrated geometry, so that both share the kinematics).

    Returns:
        (report for ``summary.json``, per trial a dict of the frames' CoMs [m]: ``time``,
        ``tables``, ``identified``, ``se`` (or None) and ``true`` (or None)).
    """
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    from . import kinematics as K
    from .identification.whole_body import (
        prior_cov,
        propagate_sd,
        whole_body,
        whole_body_jacobian,
    )

    wb = jax.jit(whole_body)
    per = {}  # name -> (B, T, ...) arrays
    per["ct"], per["It"] = (np.asarray(x) for x in wb(skel_k, batch.motion))
    per["ch"], per["Ih"] = (np.asarray(x) for x in wb(dyn.skeleton, batch.motion))
    # one Jacobian for the SE and the prior SD
    Jc, JI = whole_body_jacobian(pm, skel_k, dyn.theta, batch.motion)
    C0 = prior_cov(pm, skel_k, dyn.theta)
    per["sd"], per["sdI"] = propagate_sd(Jc, C0), propagate_sd(JI, C0)
    unc = dyn.uncertainty
    if unc is not None and unc.global_cov is not None:
        se_c, se_I = (propagate_sd(J, unc.global_cov, name="global_cov") for J in (Jc, JI))
        if np.all(np.isfinite(se_c)) and np.all(np.isfinite(se_I)):
            per["se"], per["seI"] = se_c, se_I  # a covariance not finite gives no SE
    true_motion = None
    if truth is not None:
        d_k = _joint_shift(base, truth, kin_sol, cfg)
        dt = skel_k.dtype
        on_geom = eqx.tree_at(
            lambda s: (s.mass, s.com, s.inertia),
            skel_k,
            (
                jnp.asarray(truth.mass, dt),
                jnp.asarray(np.asarray(truth.com_ref) - d_k, dt),
                jnp.asarray(truth.skeleton.inertia, dt),
            ),
        )
        per["cg"], per["Ig"] = (np.asarray(x) for x in wb(on_geom, batch.motion))
        if all("true_q" in tr for tr in trials):
            true_motion = jax.jit(jax.vmap(lambda q: K.centroidal_inertia(truth.skeleton, q)))
    valid = np.asarray(batch.valid) > 0
    rows, frames, sets = [], [], []
    for k, tr in enumerate(trials):
        idx = np.flatnonzero(valid[k])  # the batch's frames are the trial's, padded at the end
        d = {key: x[k][idx] for key, x in per.items()}
        if true_motion is not None:
            d["ctrue"], d["Itrue"] = (
                np.asarray(x)[idx] for x in true_motion(jnp.asarray(tr["true_q"]))
            )
        sets.append(d)
        rows.append({"trial": tr["name"], **_whole_body_stats(d)})
        frames.append(
            {
                "time": np.asarray(tr["time"])[idx],
                "tables": d["ct"],
                "identified": d["ch"],
                "se": d.get("se"),
                "true": d.get("ctrue"),
            }
        )
    allf = _whole_body_stats({key: np.concatenate([d[key] for d in sets]) for key in sets[0]})
    return {"trials": rows, "all": allf, "flags": _whole_body_flags(allf)}, frames


def whole_body_csv(frames, names) -> str:
    """CSV of the frames' whole-body CoM [m].

    The tables' and the identified model's, the identified one's SE, and (synthetic data) the
    truth's.
    """
    cols = ["trial", "time_s"]
    for what in ("tables", "identified", "identified_se", "true"):
        cols += [f"com_{what}_{a}_m" for a in "xyz"]
    lines = [",".join(cols)]
    for name, f in zip(names, frames, strict=True):
        for i, t in enumerate(f["time"]):
            row = [name, f"{t:.6f}"]
            for key in ("tables", "identified", "se", "true"):
                x = f[key]
                row += ["" if x is None else f"{x[i, a]:.9g}" for a in range(3)]
            lines.append(",".join(row))
    return "\n".join(lines) + "\n"


def _axis_errors(base, truth, kin_sol) -> list[dict]:
    """Angle of each tilted hinge's identified axis from the true one (and the table's)."""
    u = kin_sol.uncertainty if kin_sol is not None else None
    se = dict(zip(u.names, u.se, strict=True)) if u else {}
    est = kin_sol.skeleton if kin_sol is not None else base
    rows = []

    def angle(a, b):
        a, b = np.asarray(a, float), np.asarray(b, float)
        c = a @ b / (np.linalg.norm(a) * np.linalg.norm(b))
        return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))

    for j, a_true in truth.axis.items():
        name = base.joints[j].name
        su, sv = se.get(f"axis[{name}].u"), se.get(f"axis[{name}].v")
        rows.append(
            {
                "joint": name,
                "free": su is not None,
                "error_deg": angle(est.joints[j].axis, a_true),
                "table_error_deg": angle(base.joints[j].axis, a_true),
                # the tilt's SE: the tangents' SEs combined, as an angle
                "se_deg": float(np.degrees(np.hypot(su, sv))) if su is not None else None,
            }
        )
    return rows


def kin_sol_pm_bodies(kin_sol, base):
    """Bodies whose joint centre stage 1 identified (every non-root body)."""
    return [i for i, p in enumerate(base.parent) if p >= 0]


def _write_outputs(
    cfg, out, model_path, dyn, pm, summary, trials, batch, before, after, kin_sol, wb_frames=None
):
    out = Path(out)
    skel = dyn.skeleton
    if cfg["model"]["source"] == "mjcf":
        write_mjcf(model_path, skel, out / "model.xml")
    elif cfg["model"]["source"] == "osim":
        write_osim_inertia(model_path, skel, out / "model.osim")
    elif cfg["model"]["source"] == "template":
        from .io.mjcf import to_mjcf

        _atomic_write(out / "model.xml", to_mjcf(skel, model_name="identified"))
    params = {}
    unc = dyn.uncertainty
    se = {n: s for n, s in zip(unc.names, unc.se, strict=True)} if unc else {}
    for i, n in enumerate(skel.body_names):
        J = np.asarray(skel.inertia[i])
        params[n] = {
            "mass": float(skel.mass[i]),
            "mass_se": float(se.get(f"mass[{n}]", float("nan"))),
            "com": np.asarray(skel.com[i]).tolist(),
            "com_se": [float(se.get(f"com[{n}].{a}", float("nan"))) for a in "xyz"],
            "inertia": [J[0, 0], J[1, 1], J[2, 2], J[0, 1], J[0, 2], J[1, 2]],
            "body_pos": np.asarray(skel.body_pos[i]).tolist(),
        }
    if kin_sol is not None and kin_sol.uncertainty is not None:
        # identified hinge axes (body frame) with the SE of their tilt
        ks = dict(zip(kin_sol.uncertainty.names, kin_sol.uncertainty.se, strict=True))
        for j, jt in enumerate(skel.joints):
            if f"axis[{jt.name}].u" in ks:
                row = params[skel.body_names[skel.joint_body[j]]]
                row[f"axis_{jt.name}"] = np.asarray(jt.axis).tolist()
                tilt = np.hypot(ks[f"axis[{jt.name}].u"], ks[f"axis[{jt.name}].v"])
                row[f"axis_{jt.name}_se_deg"] = float(np.degrees(tilt))
    _atomic_write(
        out / "parameters.toml",
        "# identified segment parameters (SI units, body frames)\n" + to_toml(params),
    )
    _atomic_write(out / "summary.json", json.dumps(_jsonable(summary), indent=1))
    if cfg["identify"]["estimate_ml"]:
        _atomic_write(out / "ml_force.csv", ml_force_csv(cfg, dyn, trials, after))
    if wb_frames is not None:
        _atomic_write(
            out / "whole_body_com.csv", whole_body_csv(wb_frames, [t["name"] for t in trials])
        )
    if cfg["output"]["plots"]:
        _plots(cfg, out, dyn, pm, summary, trials, batch, before, after, kin_sol)
        if wb_frames is not None:
            _whole_body_plot(out, wb_frames, [t["name"] for t in trials])


def ml_force_csv(cfg, dyn, trials, after) -> str:
    """The estimated ML ground reaction, frame by frame, as CSV text.

    One row per trial frame: trial name, time, the estimate per contact body and their
    total (N, along ``identify.ml_axis`` of the ground frame), the total's standard error
    (empty where the data gave none) and that SE before the scaling by the SE check
    (``identify.ml_se_check``; the same where nothing was scaled), and the reference forces
    the trial carries (true or measured, and their second reading; empty where absent).
    """
    import csv
    import io

    ml = cfg["identify"]["ml_axis"]
    bodies = list(cfg["model"]["contact_bodies"])
    f_a = after[3]
    tse = None if dyn.uncertainty is None else dyn.uncertainty.ml_total_se
    fac = None if tse is None else dyn.uncertainty.ml_se_factor
    refs = ("true_force", "true_force_lowpass", "measured_force", "measured_force_raw")
    buf = io.StringIO()
    wr = csv.writer(buf, lineterminator="\n")
    wr.writerow(
        ["trial", "time_s", *(f"estimate_{b}_N" for b in bodies), "estimate_total_N"]
        + ["estimate_total_se_N", "estimate_total_se_unscaled_N"]
        + [f"{r}_total_N" for r in refs]
    )
    for k, tr in enumerate(trials):
        n = len(tr["time"])
        est = np.asarray(f_a[k, :n, :, ml])
        ref = {r: np.asarray(tr[r])[:, :, ml].sum(-1) for r in refs if r in tr}
        for i in range(n):
            row = [tr["name"], f"{float(tr['time'][i]):.6f}"]
            row += [f"{v:.6g}" for v in est[i]] + [f"{est[i].sum():.6g}"]
            row.append("" if tse is None else f"{float(tse[k, i]):.6g}")
            f = 1.0 if fac is None else float(fac[k, i])
            row.append("" if tse is None else f"{float(tse[k, i]) / f:.6g}")
            row += [f"{ref[r][i]:.6g}" if r in ref else "" for r in refs]
            wr.writerow(row)
    return buf.getvalue()


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.floating | float):
        f = float(x)
        return f if math.isfinite(f) else str(f)
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def _plots(cfg, out, dyn, pm, summary, trials, batch, before, after, kin_sol):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def save(fig, name):
        fd, tmp = tempfile.mkstemp(dir=out, prefix=f".{name}.", suffix=".png")
        os.close(fd)
        fig.savefig(tmp, dpi=90)
        plt.close(fig)
        os.replace(tmp, out / name)

    fig, ax = plt.subplots(figsize=(6, 4))
    ax.semilogy(dyn.loss_history, "o-", label="segments")
    if kin_sol is not None:
        ax.semilogy(kin_sol.loss_history, "s-", label="joint centres")
    ax.set_xlabel("step")
    ax.set_ylabel("objective 0.5 |r|^2")
    ax.legend()
    save(fig, "loss.png")
    res_b, ck_b, cf_b, f_b = before
    res_a, ck_a, cf_a, f_a = after
    B = len(trials)
    fig, ax = plt.subplots(B, 3, figsize=(12, 2.2 * B), squeeze=False)
    for k, tr in enumerate(trials):
        n = len(tr["time"])
        t = tr["time"]
        for a in range(3):
            ax[k, a].plot(t, 1000 * (ck_b[k, :n, a] - cf_b[k, :n, a]), label="before")
            ax[k, a].plot(t, 1000 * (ck_a[k, :n, a] - cf_a[k, :n, a]), label="after")
            ax[k, a].set_title(f"{tr['name']}: CoM {'xyz'[a]} kin - force [mm]", fontsize=8)
    ax[0, 0].legend(fontsize=7)
    fig.tight_layout()
    save(fig, "com_trajectory.png")
    if cfg["identify"]["estimate_ml"]:
        ml = cfg["identify"]["ml_axis"]
        fig, ax = plt.subplots(B, 1, figsize=(8, 2.2 * B), squeeze=False)
        se = dyn.uncertainty.ml_total_se if dyn.uncertainty is not None else None
        for k, tr in enumerate(trials):
            n = len(tr["time"])
            t = tr["time"]
            est = f_a[k, :n, :, ml].sum(-1)
            ax[k, 0].plot(t, est, label="estimated")
            if se is not None:
                s = se[k, :n]
                fac = dyn.uncertainty.ml_se_factor
                lab = "2 SE" if fac is None else "2 SE, scaled by the SE check"
                ax[k, 0].fill_between(t, est - 2 * s, est + 2 * s, alpha=0.25, label=lab)
                if fac is not None:
                    s0 = s / fac[k, :n]
                    ax[k, 0].fill_between(
                        t, est - 2 * s0, est + 2 * s0, alpha=0.3, label="2 SE of the model"
                    )
            for key, lab in (("true_force", "true"), ("measured_force", "measured")):
                if key in tr:
                    ax[k, 0].plot(t, np.asarray(tr[key])[:, :, ml].sum(-1), "--", label=lab)
            ax[k, 0].set_title(f"{tr['name']}: medial-lateral GRF [N]", fontsize=8)
        ax[0, 0].legend(fontsize=7)
        fig.tight_layout()
        save(fig, "ml_force.png")
    unc = dyn.uncertainty
    if unc is not None and "mass" in pm.physical_names():
        names = pm.physical_names()["mass"]
        idx = [unc.names.index(n) for n in names]
        m0 = np.asarray(pm.prior_mass)[list(pm.mass_bodies)]
        fig, ax = plt.subplots(figsize=(10, 4))
        v = 100 * (unc.value[idx] / m0 - 1)
        e = 200 * unc.se[idx] / m0
        ax.errorbar(np.arange(len(idx)), v, yerr=e, fmt="o", label="estimate (2 SE)")
        truth = summary.get("truth_errors")
        if truth:
            tm = {r["body"]: r for r in truth["mass"]}
            tv = [100 * (tm[n[5:-1]]["true"] / tm[n[5:-1]]["table"] - 1) for n in names]
            ax.plot(np.arange(len(idx)), tv, "x", label="truth")
        ax.set_xticks(np.arange(len(idx)), [n[5:-1] for n in names], rotation=70, fontsize=7)
        ax.set_ylabel("mass change vs tables [%]")
        ax.axhline(0, color="k", lw=0.5)
        ax.legend()
        fig.tight_layout()
        save(fig, "parameters.png")


def _whole_body_plot(out, frames, names):
    """``whole_body_com.png``: per trial and axis, the whole-body CoM with its 2-SE band.

    The error of the tables' and the identified model against the truth (synthetic), or the
    identified model's shift from the tables (recorded data).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    B = len(frames)
    fig, ax = plt.subplots(B, 3, figsize=(12, 2.2 * B), squeeze=False)
    for k, (name, f) in enumerate(zip(names, frames, strict=True)):
        t, ref = f["time"], f["true"] if f["true"] is not None else f["tables"]
        for a in range(3):
            d = 1000 * (f["identified"][:, a] - ref[:, a])
            if f["true"] is not None:
                ax[k, a].plot(t, 1000 * (f["tables"][:, a] - ref[:, a]), label="tables")
            ax[k, a].plot(t, d, label="identified")
            if f["se"] is not None:
                s = 2000 * f["se"][:, a]
                ax[k, a].fill_between(t, d - s, d + s, alpha=0.25, label="2 SE")
            ax[k, a].axhline(0, color="k", lw=0.5)
            what = "error vs truth" if f["true"] is not None else "identified - tables"
            ax[k, a].set_title(f"{name}: whole-body CoM {'xyz'[a]}, {what} [mm]", fontsize=8)
    ax[0, 0].legend(fontsize=7)
    fig.tight_layout()
    fd, tmp = tempfile.mkstemp(dir=out, prefix=".whole_body_com.", suffix=".png")
    os.close(fd)
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    os.replace(tmp, Path(out) / "whole_body_com.png")


# ---- command line -------------------------------------------------------------------------
def _handler(args) -> int:
    t0 = time.perf_counter()

    def say(m):
        if not args.quiet:
            print(f"[{time.perf_counter() - t0:6.1f} s] {m}", file=sys.stderr, flush=True)

    try:
        cfg = load_config(args.config, args.set)
    except ConfigError as e:
        print(f"jaxbio identify: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    from .studies import OutputExistsError, atomic_output_dir

    out = Path(args.out) if args.out else Path(cfg["output"]["folder"])
    try:
        with atomic_output_dir(out, overwrite=args.overwrite) as tmp:
            summary = run(
                cfg,
                tmp,
                base_dir=Path(args.config).resolve().parent,
                say=say,
                progress=not args.quiet,
            )
    except OutputExistsError as e:
        print(f"jaxbio identify: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except ConfigError as e:
        print(f"jaxbio identify: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except (ValueError, FileNotFoundError, NotImplementedError, RuntimeError) as e:
        print(f"jaxbio identify: error: {e}", file=sys.stderr)
        return EXIT_FAILURE
    if not args.quiet:
        print(results_table(summary))
    return EXIT_OK


def results_table(summary: dict) -> str:
    """Plain-text summary of a run."""
    lines = []
    s = summary["segments"]
    lines.append(f"segments: {s['status']} ({s['steps']} steps, {s['wall_time_s']:.1f} s)")
    r = summary["root_residual_rms"]
    lines.append(
        f"root residual RMS: force {r['before']['force_N']:.2f} -> {r['after']['force_N']:.2f} N, "
        f"moment {r['before']['moment_Nm']:.2f} -> {r['after']['moment_Nm']:.2f} N m"
    )
    for row in summary.get("ml_force", []):
        lines.append(
            f"ML force {row['trial']}: RMS {row['rms_N']:.2f} N = {row['rms_pct_of_peak']:.1f} % "
            f"of peak {row['peak_N']:.1f} N ({row['reference']})"
            + (
                f"; SE {row['se_rms_N']:.2f} N RMS, {100 * row['within_2se']:.0f} % of frames "
                "within 2 SE"
                if row.get("within_2se") is not None
                else ""
            )
            + (
                f"; against the {row['also']['reference']}: {row['also']['rms_N']:.2f} N = "
                f"{row['also']['rms_pct_of_peak']:.1f} % of its peak {row['also']['peak_N']:.1f} N"
                + (
                    f", {100 * row['also']['within_2se']:.0f} % within 2 SE"
                    if row["also"].get("within_2se") is not None
                    else ""
                )
                if "also" in row
                else ""
            )
        )
    a = summary.get("ml_force_all")
    if a:
        lines.append(
            f"ML force, all {a['frames']} frames: RMS {a['rms_N']:.2f} N = "
            f"{a['rms_pct_of_peak']:.1f} % of the peak {a['peak_N']:.1f} N"
            + (
                f"; against the {a['also']['reference']}: {a['also']['rms_N']:.2f} N"
                if "also" in a
                else ""
            )
        )
        if a.get("within_2se") is not None:
            lines.append(
                f"  {100 * a['within_2se']:.0f} % of the frames within 2 SE"
                + (
                    f" ({100 * a['within_2se_unscaled']:.0f} % before the SE check's scaling)"
                    if a.get("within_2se_unscaled") is not None
                    else ""
                )
            )
        chk = summary.get("ml_se_check")
        if chk:
            name = "xyz"[chk["axis"]]
            lines.append(
                f"  SE check on the measured {name} force (estimated the same way): RMS error / "
                "SE per trial, steady / near contact changes: "
                + ", ".join(
                    f"{r['ratio_steady']:.2f}/{r['ratio_transition']:.2f}"
                    if r["ratio"] is not None
                    else "-"
                    for r in chk["trials"]
                )
                + ("; ML-force SEs scaled by max(1, ratio)" if chk["applied"] else "")
            )
        if "baselines" in a:
            b = a["baselines"]
            lines.append(
                f"  for scale, the same RMS of a zero estimate: {b['zero_N']:.2f} N; of body mass "
                f"x the kinematic CoM's ML acceleration (table model, zero off contact): "
                f"{b['kinematic_com_N']:.2f} N"
            )
    te = summary.get("truth_errors")
    if te:
        t = te["targets"]
        lines.append(
            f"masses within 3 % (> 2 kg): {t['mass_within_3pct_over_2kg']}/{t['n_over_2kg']}; "
            f"max CoM error {t['com_max_error_mm']:.1f} mm; 2-SE coverage: masses "
            f"{100 * t['mass_coverage_2se']:.0f} %, CoMs {100 * t['com_coverage_2se']:.0f} %"
        )
        if "joint_max_excited_error_mm" in t:
            cov = t.get("joint_coverage_2se")
            lines.append(
                "max joint-centre error (excited components): "
                f"{t['joint_max_excited_error_mm']:.2f} mm"
                + (f"; 2-SE coverage {100 * cov:.0f} % of components" if cov is not None else "")
            )
        for r in te.get("joint_axes", []):
            se = f", SE {r['se_deg']:.2f} deg" if r["se_deg"] is not None else " (not freed)"
            lines.append(
                f"hinge axis {r['joint']}: {r['error_deg']:.2f} deg from the truth{se} "
                f"(table axis: {r['table_error_deg']:.2f} deg)"
            )
    wb = (summary.get("whole_body") or {}).get("all")
    if wb:
        se = (
            " (SE x/y/z " + "/".join(f"{x:.1f}" for x in wb["com_se_mm"]) + " mm RMS)"
            if "com_se_mm" in wb
            else ""
        )
        lines.append(
            f"whole-body CoM over the trials' postures: moved {wb['com_change_mm']:.1f} mm RMS "
            f"from the tables'{se}; the tables' priors allow x/y/z "
            + "/".join(f"{x:.1f}" for x in wb["com_prior_sd_mm"])
            + f" mm (1 SD); centroidal inertia changed {wb['inertia_change_pct']:.1f} % "
            f"(prior SD {wb['inertia_prior_sd_pct']:.1f} %)"
        )
        e = wb.get("com_error_mm")
        if e:
            cov = (
                f", {100 * e['within_2se']:.0f} % of frame components within 2 SE"
                if "within_2se" in e
                else ""
            )
            lines.append(
                f"  whole-body CoM error vs the truth: tables {e['tables']:.1f} mm -> identified "
                f"{e['identified']:.1f} mm RMS (max {e['identified_max']:.1f} mm{cov}; the true "
                f"segments on the analysed kinematics: {e['kinematics']:.1f} mm); centroidal "
                f"inertia {wb['inertia_error_pct']['tables']:.1f} % -> "
                f"{wb['inertia_error_pct']['identified']:.1f} %"
            )
    if summary.get("flags"):
        lines.append(f"{len(summary['flags'])} flag(s):")
        lines += [f"  - {f}" for f in summary["flags"]]
    return "\n".join(lines)


def add_parser(subparsers) -> None:
    """Register ``jaxbio identify`` on an ``argparse`` subparsers object."""
    p = subparsers.add_parser(
        "identify",
        help="identify segment masses, CoMs, joint centres and the ML ground reaction",
        description=__doc__.split("\n\n")[0],
    )
    p.add_argument("config", help="identification configuration (.toml)")
    p.add_argument("--out", help="output folder (default: [output] folder of the config)")
    p.add_argument("--overwrite", action="store_true", help="replace a non-empty output folder")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override a configuration value (read as TOML), repeatable",
    )
    p.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=_handler)
