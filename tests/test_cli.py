import csv
import json
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from jaxbio import cli

REPO = Path(__file__).resolve().parents[1]
CONFIG = REPO / "configs" / "seated_push.toml"

# a short, noise-free trial and a tiny animation keep the end-to-end run fast
FAST = [
    "trial.duration_s=2.0",
    "trial.noise.enabled=false",
    "filter.kinematics_cutoff_hz=25.0",
    "analyses.phases.plateau_window_s=0.8",
    "output.animation_frames=3",
    "output.dpi=50",
]


def _sets(items):
    out = []
    for it in items:
        out += ["--set", it]
    return out


def test_help_lists_run(capsys):
    with pytest.raises(SystemExit) as e:
        cli.main(["--help"])
    assert e.value.code == 0
    assert "run" in capsys.readouterr().out
    assert cli.main([]) == 2


def test_refuses_a_non_empty_output_folder(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    assert cli.main(["run", str(CONFIG), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "not empty" in err and "--overwrite" in err
    assert (out / "keep.txt").read_text() == "mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no temp folder left


def test_config_errors_name_the_key(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('[study]\nkind = "seated_push"\n[subject]\nmass_kg = "a lot"\nstature_m = 1.7\n')
    assert cli.main(["run", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "`subject.mass_kg`" in err and "'a lot' (string)" in err
    assert cli.main(["run", str(CONFIG), "--set", "trial.sede=1"]) == 2
    assert "`trial.sede`" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_plugins_are_registered_and_broken_ones_reported(monkeypatch, capsys):
    mod = types.ModuleType("jaxbio.cli_ik")

    def add_parser(sub):
        p = sub.add_parser("ik", help="test plugin")
        p.add_argument("x")
        p.set_defaults(func=lambda args: 7 if args.x == "go" else 0)

    mod.add_parser = add_parser
    monkeypatch.setitem(sys.modules, "jaxbio.cli_ik", mod)
    broken = types.ModuleType("jaxbio.cli_scale")  # no add_parser
    monkeypatch.setitem(sys.modules, "jaxbio.cli_scale", broken)
    assert cli.main(["ik", "go"]) == 7
    assert cli.main(["scale"]) == 1
    assert "jaxbio.cli_scale has no add_parser" in capsys.readouterr().err


@pytest.mark.slow  # ~35 s; the study itself is tested in test_seated_push.py
def test_end_to_end_run_writes_the_output_folder(tmp_path, capsys):
    out = tmp_path / "results"
    assert cli.main(["run", str(CONFIG), "--out", str(out), *_sets(FAST)]) == 0
    captured = capsys.readouterr()
    assert "bar force recomputed" in captured.out  # the results table
    assert "inverse dynamics" in captured.err  # progress
    names = {p.name for p in out.iterdir()}
    expected = {
        "summary.json",
        "joint_efforts_dynamic.csv",
        "joint_efforts_dynamic.sto",
        "joint_efforts_quasi_static.csv",
        "joint_efforts_quasi_static.sto",
        "coordinates.sto",
        "loads.csv",
        "fig4_joint_efforts.png",
        "fig5_dynamic_vs_quasi_static.png",
        "fig5b_dynamic_minus_quasi_static.png",
        "fig6_com_cop.png",
        "fig7_configurations.png",
        "fig8_bar_force_accelerations.png",
        "fig_validation.png",
        "animation.gif",
    }
    assert expected <= names
    assert [p.name for p in tmp_path.iterdir()] == ["results"]  # temp folder renamed away
    s = json.loads((out / "summary.json").read_text())
    for key in (
        "bar_force_error_mean_pct",
        "bar_force_error_max_pct",
        "quasi_static_equals_dynamic_at_rest_max_abs",
        "phase_times_s",
        "gaughran_dempster_fx_final_N",
        "measured_fx_final_N",
    ):
        assert key in s
    assert s["frames"] == 501
    assert s["quasi_static_equals_dynamic_at_rest_max_abs"] < 1e-9
    assert s["bar_force_error_mean_pct"] < 0.01  # noise-free: filter and differencing only
    assert np.allclose(s["phase_times_s"], [0.16, 0.82], atol=1 / 250)
    with open(out / "joint_efforts_dynamic.csv") as fh:
        rows = list(csv.reader(fh))
    assert rows[0][:4] == ["time_s", "elbow_Fx_N", "elbow_Fz_N", "elbow_My_Nm"]
    assert len(rows) == 502 and len(rows[0]) == 22
    sto = (out / "joint_efforts_dynamic.sto").read_text().splitlines()
    assert "endheader" in sto
    assert (out / "fig4_joint_efforts.png").read_bytes()[:4] == b"\x89PNG"
    assert (out / "animation.gif").read_bytes()[:3] == b"GIF"
    # a second run refuses, --overwrite replaces
    assert cli.main(["run", str(CONFIG), "--out", str(out), "-q", *_sets(FAST)]) == 2
    stamp = (out / "summary.json").stat().st_mtime_ns
    more = [*FAST, "output.figures=false", "output.animation=false"]
    assert cli.main(["run", str(CONFIG), "--out", str(out), "--overwrite", "-q", *_sets(more)]) == 0
    assert (out / "summary.json").stat().st_mtime_ns != stamp
    assert not (out / "fig4_joint_efforts.png").exists()
    assert [p.name for p in tmp_path.iterdir()] == ["results"]
