"""`jaxbio identify` end to end on the built-in template model (no shared data needed)."""

import json
import tomllib

import numpy as np
import pytest

import jaxbio
from jaxbio.cli import main

CONFIG = """
precision = "float64"

[model]
source = "template"
body_mass = 70.0
stature = 1.70
markers = "auto"
contact_bodies = ["r_foot", "l_foot"]

[synthetic]
enabled = true
seed = 1
trials = ["sway"]
rate = 100.0

[kinematics]
joint_centres = false

[identify]
estimate_ml = true

[optimiser]
name = "lm"
steps = 4

[output]
plots = true
"""


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    d = tmp_path_factory.mktemp("identify")
    cfg = d / "tiny.toml"
    cfg.write_text(CONFIG)
    out = d / "out"
    status = main(["identify", str(cfg), "--out", str(out), "-q"])
    return status, cfg, out


def test_identify_runs_and_writes_every_output(run):
    status, cfg, out = run
    assert status == 0
    for name in (
        "summary.json",
        "parameters.toml",
        "model.xml",
        "loss.png",
        "com_trajectory.png",
        "ml_force.png",
        "parameters.png",
        "ml_force.csv",
    ):
        assert (out / name).stat().st_size > 0, name
    assert cfg.read_text() == CONFIG  # the input is left as it was


def test_identified_model_file_holds_the_estimates(run):
    _, _, out = run
    params = tomllib.loads((out / "parameters.toml").read_text())
    skel = jaxbio.load_mjcf(str(out / "model.xml"), warn=False)
    for i, b in enumerate(skel.body_names):
        np.testing.assert_allclose(float(skel.mass[i]), params[b]["mass"], rtol=1e-9)
        np.testing.assert_allclose(np.asarray(skel.com[i]), params[b]["com"], atol=1e-9)
    # total body mass is kept by the parameter map
    np.testing.assert_allclose(float(skel.mass.sum()), 70.0, rtol=1e-9)


def test_identify_summary_reports_improvement_and_calibrated_ml_force(run):
    _, _, out = run
    s = json.loads((out / "summary.json").read_text())
    r = s["root_residual_rms"]
    assert r["after"]["force_N"] < r["before"]["force_N"]
    assert r["after"]["moment_Nm"] < r["before"]["moment_Nm"]
    hist = s["segments"]["loss_history"]
    assert hist[-1] < hist[0]
    (ml,) = s["ml_force"]
    assert ml["reference"] == "true_force"
    assert ml["rms_pct_of_peak"] < 10.0
    # also against the truth in the analysis band (12 Hz low-pass, as the measured forces)
    assert ml["also"]["reference"] == "true force, 12 Hz low-pass"
    assert 0 < ml["also"]["rms_N"] and abs(ml["also"]["peak_N"] / ml["peak_N"] - 1) < 0.2
    # the 2-SE band of the total ML force holds the truth, and it is not uselessly wide
    assert ml["within_2se"] >= 0.9
    assert ml["also"]["within_2se"] >= 0.9  # and the truth in the analysis band
    assert ml["se_rms_N"] < 0.2 * ml["peak_N"]
    assert s["truth_errors"]["targets"]["mass_coverage_2se"] >= 0.8
    # the GLS re-estimate: AR(p) models of the first fit's residuals and the smoothing scale
    # that the evidence chose for the trial (one of the grid's values)
    ts = s["term_scale"]
    assert np.asarray(ts["root_residual"]["acf"]).shape[0] == 6
    (scale,) = ts["smoothness"]["evidence_scale"]
    assert 1e-2 <= scale <= 1e3


def test_whole_body_com_is_what_the_identification_gets_right(run):
    """The single masses stay near the tables (mass moved across a joint is invisible to the
    CoM), but the whole-body CoM over the trial's postures comes close to the truth's, and its
    SE covers the error."""
    _, _, out = run
    s = json.loads((out / "summary.json").read_text())
    (row,) = s["whole_body"]["trials"]
    assert row["trial"] == "sway"
    e, eg = row["com_error_mm"], row["com_error_segments_mm"]
    assert e["identified"] < 0.3 * e["tables"]
    assert eg["identified"] < 0.5 * eg["tables"]
    assert e["within_2se"] >= 0.8
    assert all(0 < x < 20 for x in row["com_se_mm"])
    ie = row["inertia_error_pct"]
    assert ie["identified"] < ie["tables"]
    # the truth differs from the tables within the priors: the move is a few prior SDs at most
    # and nothing is flagged
    assert all(0 < z < 3 for z in row["com_change_prior_z"])
    assert 0 < row["inertia_prior_sd_pct"] and s["whole_body"]["flags"] == []
    # one trial: the pooled figures are the trial's
    a = s["whole_body"]["all"]
    assert a["com_error_mm"]["identified"] == pytest.approx(e["identified"], rel=1e-12)
    # RMS of the distance = root sum of the axes' RMS
    assert np.linalg.norm(a["com_error_mm"]["identified_per_axis"]) == pytest.approx(
        e["identified"], rel=1e-9
    )
    from jaxbio.cli_identify import results_table

    assert "whole-body CoM error vs the truth: tables" in results_table(s)


def test_ml_force_csv_holds_the_estimate_that_the_summary_scores(run):
    import csv

    _, _, out = run
    rows = list(csv.DictReader((out / "ml_force.csv").open()))
    s = json.loads((out / "summary.json").read_text())
    (ml,) = s["ml_force"]
    assert {r["trial"] for r in rows} == {ml["trial"]}
    t = np.array([float(r["time_s"]) for r in rows])
    assert np.all(np.diff(t) > 0)
    est = np.array([[float(r["estimate_r_foot_N"]), float(r["estimate_l_foot_N"])] for r in rows])
    total = np.array([float(r["estimate_total_N"]) for r in rows])
    np.testing.assert_allclose(est.sum(1), total, rtol=1e-5, atol=1e-3)
    ref = np.array([float(r["true_force_total_N"]) for r in rows])
    rms = np.sqrt(np.mean((total - ref) ** 2))
    np.testing.assert_allclose(rms, ml["rms_N"], rtol=1e-4)
    se = np.array([float(r["estimate_total_se_N"]) for r in rows])
    np.testing.assert_allclose(np.sqrt(np.mean(se**2)), ml["se_rms_N"], rtol=1e-4)
    assert all(r["measured_force_total_N"] == "" for r in rows)  # synthetic: no measurement
    # pooled over the trials' frames (one trial here: the trial's own figures)
    pooled = s["ml_force_all"]
    assert pooled["frames"] == len(rows)
    for key in ("rms_N", "peak_N", "within_2se"):
        np.testing.assert_allclose(pooled[key], ml[key], rtol=1e-12)
    np.testing.assert_allclose(pooled["also"]["rms_N"], ml["also"]["rms_N"], rtol=1e-12)
    # for scale: a zero estimate scores the reference's own RMS
    np.testing.assert_allclose(pooled["baselines"]["zero_N"], np.sqrt(np.mean(ref**2)), rtol=1e-5)
    assert np.isfinite(pooled["baselines"]["kinematic_com_N"])
    assert pooled["baselines"]["kinematic_com_N"] > 0


def test_existing_output_is_not_overwritten_without_the_flag(run, capsys):
    _, cfg, out = run
    before = (out / "summary.json").read_bytes()
    status = main(["identify", str(cfg), "--out", str(out), "-q"])
    assert status != 0
    assert "overwrite" in capsys.readouterr().err
    assert (out / "summary.json").read_bytes() == before


def _check_osim_write(src, tmp_path):
    """New masses/CoMs/inertias written into a copy of ``src`` are what jaxbio reads back."""
    import equinox as eqx

    from jaxbio.cli_identify import write_osim_inertia
    from jaxbio.io import load_osim

    skel = load_osim(src)
    rng = np.random.default_rng(0)
    k = 1.0 + 0.1 * rng.standard_normal(len(skel.body_names))
    new = eqx.tree_at(
        lambda s: (s.mass, s.com, s.inertia),
        skel,
        (
            np.asarray(skel.mass) * k,
            np.asarray(skel.com) + 0.01 * rng.standard_normal(np.shape(skel.com)),
            np.asarray(skel.inertia) * k[:, None, None],
        ),
    )
    before = src.read_bytes()
    written = write_osim_inertia(src, new, tmp_path / "model.osim")
    assert src.read_bytes() == before
    assert len(written) == len(skel.body_names)
    back = load_osim(tmp_path / "model.osim")
    assert back.body_names == skel.body_names
    for f in ("mass", "com", "inertia"):
        np.testing.assert_allclose(getattr(back, f), getattr(new, f), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(back.body_pos, skel.body_pos, atol=1e-12)
    return skel, new


def test_identified_osim_keeps_the_opensim3_form(tmp_path):
    from test_opensim_model import _LEGACY

    src = tmp_path / "legacy.osim"
    src.write_text(_LEGACY)
    _check_osim_write(src, tmp_path)
    text = (tmp_path / "model.osim").read_text()
    assert "<inertia_xx>" in text and "<inertia>" not in text


@pytest.mark.parametrize(
    "rel",
    [
        "opensim_models_generic/Models/Gait2354_Simbody/gait2354_simbody.osim",
        "opensim_models_generic/Models/Rajagopal/Rajagopal2016.osim",
        "opensim_hamner2010_running/outputReference/subject02_scaled.osim",
    ],
)
def test_identified_osim_carries_the_new_segment_parameters(rel, shared_data, tmp_path):
    skel, new = _check_osim_write(shared_data / rel, tmp_path)
    try:  # OpenSim itself reads the written model and sees the new masses
        import opensim
    except ImportError:
        return
    model = opensim.Model(str(tmp_path / "model.osim"))
    bodies = model.getBodySet()
    for i in range(bodies.getSize()):
        b = bodies.get(i)
        j = skel.body_names.index(b.getName())
        assert b.getMass() == pytest.approx(float(new.mass[j]), rel=1e-10)


def test_free_bodies_that_the_model_lacks_are_refused(tmp_path, capsys):
    cfg = tmp_path / "bad.toml"
    cfg.write_text(CONFIG.replace("estimate_ml = true", 'estimate_ml = true\nbodies = ["trunk"]'))
    out = tmp_path / "out"
    assert main(["identify", str(cfg), "--out", str(out), "-q"]) != 0
    err = capsys.readouterr().err
    assert "identify.bodies: no body named 'trunk'" in err and "'pelvis'" not in err
    assert "pelvis" in err  # the model's bodies are listed
    assert not out.exists() or not any(out.iterdir())


def test_recorded_running_is_split_into_trials_at_flight_phases(shared_data):
    from pathlib import Path

    from jaxbio import cli_identify as ci

    cfg_path = Path(__file__).resolve().parents[1] / "configs" / "identify_running.toml"
    if not (shared_data / "opensim_hamner2010_running").is_dir():
        pytest.skip("Hamner running data not found")
    msgs = []
    trials = {}
    for on in (True, False):
        # OpenSim's coordinates (the .mot): the same contact phases, without the IK's cost
        sets = [f"opensim.split_in_flight={str(on).lower()}", 'opensim.ik_setup=""']
        cfg = ci.load_config(cfg_path, sets)
        base, info, _ = ci._load_model(cfg, cfg_path.parent)
        trials[on] = ci.opensim_trials(cfg, base, info, cfg_path.parent, msgs.append)
    rate = 1.0 / (trials[False][0]["time"][1] - trials[False][0]["time"][0])
    # the plain split: trials of 1.5 s, some of them starting in stance
    assert all(abs(len(t["time"]) / rate - 1.5) < 0.02 for t in trials[False][:-1])
    assert any(t["contact"][0].any() for t in trials[False][1:])
    # moved: every trial starts and ends in flight (no contact loaded), within 0.25 s of the
    # plain boundaries, and the trials are consecutive frames of the recording
    moved = trials[True]
    assert len(moved) == len(trials[False])
    for t in moved:
        assert not t["contact"][0].any() and not t["contact"][-1].any(), t["name"]
        assert abs(len(t["time"]) / rate - 1.5) < 0.5
    starts = [float(t["name"].split("[")[1][:-2]) for t in moved]
    for a, b in zip(moved[:-1], starts[1:], strict=True):
        a0 = float(a["name"].split("[")[1][:-2])
        assert abs(a0 + len(a["time"]) / rate - b) < 0.01
    assert any("split at flight phases" in m for m in msgs)


def test_identified_mjcf_carries_tilted_hinge_axes(tmp_path):
    import jax

    from jaxbio.cli_identify import write_mjcf
    from jaxbio.identification import params as PM

    jax.config.update("jax_enable_x64", True)
    from test_identification import MINI

    src = tmp_path / "mini.xml"
    src.write_text(MINI)
    skel = jaxbio.load_mjcf(str(src))
    pm = PM.param_map(skel, masses=False, com=False, joint_axes=["r_shank", "l_foot"])
    th = pm.init(skel)
    th["body"]["axis"] = th["body"]["axis"] + np.array([[5.0, -3.0], [0.0, 7.0]])
    new = pm.to_skeleton(th, skel)
    write_mjcf(src, new, tmp_path / "model.xml")
    back = jaxbio.load_mjcf(str(tmp_path / "model.xml"))
    for j in pm.axis_joints:
        np.testing.assert_allclose(back.joints[j].axis, new.joints[j].axis, atol=1e-9)
        assert not np.allclose(back.joints[j].axis, skel.joints[j].axis, atol=1e-3)
    assert src.read_text() == MINI


# ~95 s: the registration itself runs by default in test_identification.py
@pytest.mark.slow
def test_markers_registered_on_the_trial_itself_before_ik(shared_data, tmp_path):
    """Misplaced model markers are moved back onto their segments by the registration."""
    import jax

    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp

    from jaxbio import cli_identify as ci
    from jaxbio import opensim_id as oid
    from jaxbio.io.opensim import load_osim_with_info, world_to_osim
    from jaxbio.io.opensim_files import read_table, write_trc
    from jaxbio.io.opensim_setup import read_ik_setup

    d = shared_data / "opensim_hamner2010_running"
    if not d.is_dir():
        pytest.skip("Hamner running data not found")
    model = d / "outputReference" / "subject02_scaled.osim"
    skel, info = load_osim_with_info(model)
    st = read_ik_setup(d / "Setup_IK.xml")
    # a motion the model fits: the model's own markers along 120 frames of OpenSim's IK
    inp = oid.load_id_inputs(
        (skel, info), str(d / "produced_opensim46" / "subject02_running_ik_opensim46.mot")
    )
    q = inp.q[:120]
    pos = np.asarray(jax.vmap(lambda x: jaxbio.marker_positions(skel, x))(jnp.asarray(q)))
    tracked = [t.name for t in st.tasks if t.kind == "marker" and t.apply and t.weight > 0]
    names = [n for n in skel.marker_names if n in tracked]
    idx = [skel.marker_names.index(n) for n in names]
    # the model used for IK has three markers misplaced on their segments by 4-6 cm
    moved = {"R.Shank.Front": [0.04, 0.0, 0.0], "L.Thigh.Rear": [0.0, -0.05, 0.02],
             "Sternum": [0.0, 0.0, 0.06]}  # fmt: skip
    bad = skel
    for n, v in moved.items():
        k = skel.marker_names.index(n)
        bad = eqx_set_marker(bad, k, np.asarray(skel.marker_pos[k]) + v)
    trc = tmp_path / "trial.trc"
    write_trc(trc, (inp.time[:120], tuple(names), np.asarray(world_to_osim(pos[:, idx]))))
    before = trc.read_bytes()
    oc = {"ik_setup": str(d / "Setup_IK.xml"), "markers": str(trc), "register_markers": False,
          "marker_sd": 0.03}  # fmt: skip
    msgs = []
    r0, _ = ci.ik_from_markers(bad, info, oc, tmp_path, tmp_path / "plain.mot", msgs.append)
    oc["register_markers"] = True
    r_a, r_b = ci.ik_from_markers(bad, info, oc, tmp_path, tmp_path / "ik.mot", msgs.append)
    assert r0 == pytest.approx(r_a)
    assert r0 > 0.01  # the misplaced markers: over 1 cm RMS
    assert r_b < 0.1 * r0 and r_b < 2e-3, (r0, r_b)
    assert "registered" in msgs[-1]
    # the written coordinates are OpenSim's file format, one row per frame
    table = read_table(tmp_path / "ik.mot")
    assert table.data.shape[0] == 120
    assert trc.read_bytes() == before  # the input is left as it was


def eqx_set_marker(skel, k, p):
    import equinox as eqx
    import jax.numpy as jnp

    return eqx.tree_at(lambda s: s.marker_pos, skel, skel.marker_pos.at[k].set(jnp.asarray(p)))


def test_ml_force_se_is_scaled_by_the_check_on_the_measured_horizontal_force(run):
    import csv

    _, _, out = run
    s = json.loads((out / "summary.json").read_text())
    chk = s["ml_se_check"]
    assert chk["axis"] == 0 and chk["applied"]  # the AP force, measured, estimated alike
    (row,) = chk["trials"]
    assert np.isfinite(row["ratio"]) and row["ratio"] > 0 and row["se_rms_N"] > 0
    # a sway has no contact changes: all its frames take the steady zone's factor
    assert row["ratio_steady"] == row["ratio"]
    (fk,) = chk["factor"]
    assert fk["steady"] == max(row["ratio"], 1.0)
    # the CSV holds the SE before and after the scaling, and the summary's coverage before
    # the scaling is that of the unscaled band
    rows = list(csv.DictReader((out / "ml_force.csv").open()))

    def col(k):
        return np.array([float(r[k]) for r in rows])

    se, se_u = col("estimate_total_se_N"), col("estimate_total_se_unscaled_N")
    on = se_u > 0
    assert on.any()
    np.testing.assert_allclose(se[on] / se_u[on], fk["steady"], rtol=1e-4)  # 6 digits
    err = np.abs(col("estimate_total_N") - col("true_force_total_N"))
    (ml,) = s["ml_force"]
    one = 1.5 / on.sum()  # a frame at the band's edge may flip with 6 digits
    np.testing.assert_allclose(
        ml["within_2se_unscaled"], np.mean(err[on] <= 2 * se_u[on]), rtol=0, atol=one
    )
    np.testing.assert_allclose(ml["within_2se"], np.mean(err[on] <= 2 * se[on]), rtol=0, atol=one)


def test_results_table_reports_the_ml_force_and_its_se_check(run):
    from jaxbio.cli_identify import results_table

    _, _, out = run
    s = json.loads((out / "summary.json").read_text())
    text = results_table(s)
    (ml,) = s["ml_force"]
    assert f"ML force {ml['trial']}: RMS {ml['rms_N']:.2f} N" in text
    (r,) = s["ml_se_check"]["trials"]
    assert "SE check on the measured x force" in text
    assert f"{r['ratio_steady']:.2f}/{r['ratio_transition']:.2f}" in text
    assert f"{100 * s['ml_force_all']['within_2se']:.0f} % of the frames within 2 SE" in text


def _identify_running_script():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "experiments" / "identify_running.py"
    spec = importlib.util.spec_from_file_location("identify_running_script", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_running_experiment_takes_another_recording_of_the_same_layout(tmp_path, shared_data):
    from pathlib import Path

    from jaxbio import cli_identify as ci

    mod = _identify_running_script()
    rec = tmp_path / "subject05"
    (rec / "ref").mkdir(parents=True)
    for name in ("Setup_IK.xml", "External_Loads.xml", "ref/subject05_scaled.osim"):
        (rec / name).write_text("<OpenSimDocument/>")
    with pytest.raises(FileNotFoundError, match="OpenSim IK result"):
        mod.data_overrides(rec, opensim_ik=True)
    (rec / "ref" / "subject05_running_ik.mot").write_text("")
    sets = mod.data_overrides(rec, opensim_ik=True)
    cfg_path = Path(__file__).resolve().parents[1] / "configs" / "identify_running.toml"
    cfg = ci.load_config(cfg_path, sets)
    assert Path(cfg["model"]["path"]) == rec / "ref" / "subject05_scaled.osim"
    assert Path(cfg["opensim"]["ik_setup"]) == rec / "Setup_IK.xml"
    assert Path(cfg["opensim"]["external_loads"]) == rec / "External_Loads.xml"
    assert Path(cfg["opensim"]["coordinates"]) == rec / "ref" / "subject05_running_ik.mot"
    # what is missing or ambiguous is named, with the argument
    (rec / "ref" / "subject05_scaled_v2.osim").write_text("")
    with pytest.raises(FileNotFoundError, match=r"`--data`: expected one scaled model .* found 2"):
        mod.data_overrides(rec)
    (rec / "External_Loads.xml").unlink()
    with pytest.raises(FileNotFoundError, match="External_Loads.xml"):
        mod.data_overrides(rec)
    assert mod.main(["--data", str(tmp_path / "nowhere")]) == 2
    # on the shipped recording, the overrides name the files the config names
    ham = shared_data / "opensim_hamner2010_running"
    if ham.is_dir():
        default = ci.load_config(cfg_path, [])
        named = ci.load_config(cfg_path, mod.data_overrides(ham, opensim_ik=True))
        for sec, key in (("model", "path"), ("opensim", "ik_setup"),
                         ("opensim", "external_loads"), ("opensim", "coordinates")):  # fmt: skip
            want = (cfg_path.parent / default[sec][key]).resolve()
            assert Path(named[sec][key]) == want, key
