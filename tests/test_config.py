from pathlib import Path

import pytest

from jaxbio.config import (
    ConfigError,
    Option,
    Table,
    apply_overrides,
    load_study_config,
    load_toml,
    parse_override,
    validate,
)

REPO = Path(__file__).resolve().parents[1]
CONFIGS = sorted((REPO / "configs").glob("*.toml"))
# `jaxbio identify` configurations have their own schema (jaxbio.cli_identify.SCHEMA);
# every other configuration is a study run by `jaxbio run`.
STUDY_CONFIGS = [p for p in CONFIGS if not p.name.startswith("identify_")]
IDENTIFY_CONFIGS = [p for p in CONFIGS if p.name.startswith("identify_")]


def _minimal():
    return {"study": {"kind": "seated_push"}, "subject": {"mass_kg": 70, "stature_m": 1.7}}


def _problems(doc):
    with pytest.raises(ConfigError) as e:
        load_study_config(doc)
    return e.value.problems, str(e.value)


@pytest.mark.parametrize("path", STUDY_CONFIGS, ids=[p.name for p in STUDY_CONFIGS])
def test_every_repository_study_config_loads(path):
    cfg = load_study_config(path)
    assert cfg.path == path
    from jaxbio.studies import STUDIES

    assert cfg.kind in STUDIES and cfg.kind == path.stem


@pytest.mark.parametrize("path", IDENTIFY_CONFIGS, ids=[p.name for p in IDENTIFY_CONFIGS])
def test_every_repository_identify_config_loads(path):
    from jaxbio.cli_identify import load_config

    cfg = load_config(path)
    assert isinstance(cfg, dict) and cfg
    # a study loader must refuse it with a message naming the missing table, not crash
    with pytest.raises(ConfigError, match="study"):
        load_study_config(path)


def test_configs_are_partitioned():
    assert STUDY_CONFIGS and IDENTIFY_CONFIGS
    assert sorted(STUDY_CONFIGS + IDENTIFY_CONFIGS) == CONFIGS


def test_defaults_are_filled_and_integers_become_floats():
    cfg = load_study_config(_minimal())
    d = cfg.data
    assert d["subject"]["mass_kg"] == 70.0 and isinstance(d["subject"]["mass_kg"], float)
    assert d["subject"]["sex"] == "male"
    assert d["filter"]["cutoff_hz"] == 25.0
    assert d["trial"]["rate_hz"] == 250.0
    assert d["trial"]["noise"]["enabled"] is True
    assert d["analyses"]["phases"]["onset_fraction"] == 0.05
    assert d["model"]["seat_height_m"] is None
    assert d["output"]["animation_window_s"] == [0.0, 1.5]


def test_missing_key_is_named():
    doc = _minimal()
    del doc["subject"]["mass_kg"]
    problems, text = _problems(doc)
    assert len(problems) == 1
    assert "`subject.mass_kg`" in problems[0] and "missing required key" in problems[0]
    assert "a number" in problems[0]


def test_missing_table_is_named():
    doc = _minimal()
    del doc["subject"]
    problems, _ = _problems(doc)
    assert any("`subject`" in p and "missing table" in p for p in problems)


def test_wrong_type_names_key_expected_and_arrived():
    doc = _minimal()
    doc["subject"]["mass_kg"] = "heavy"
    problems, _ = _problems(doc)
    assert problems == ["`subject.mass_kg`: expected a number > 0, got 'heavy' (string)"]
    doc = _minimal()
    doc["trial"] = {"seed": True}
    problems, _ = _problems(doc)
    assert "`trial.seed`" in problems[0] and "an integer" in problems[0]
    assert "True (boolean)" in problems[0]
    doc = _minimal()
    doc["subject"]["sex"] = "m"
    problems, _ = _problems(doc)
    assert "'male', 'female'" in problems[0] and "'m' (string)" in problems[0]
    doc = _minimal()
    doc["filter"] = {"cutoff_hz": -3}
    problems, _ = _problems(doc)
    assert "`filter.cutoff_hz`" in problems[0] and "> 0" in problems[0]


def test_unknown_key_is_named_with_a_suggestion():
    doc = _minimal()
    doc["trial"] = {"sed": 3}
    problems, _ = _problems(doc)
    assert len(problems) == 1
    assert "`trial.sed`: unknown key" in problems[0]
    assert "did you mean `seed`?" in problems[0]
    doc = _minimal()
    doc["ouput"] = {}
    problems, _ = _problems(doc)
    assert "`ouput`" in problems[0] and "`output`" in problems[0]


def test_all_problems_are_reported_together():
    doc = _minimal()
    doc["subject"]["mass_kg"] = "x"
    doc["trial"] = {"sed": 1, "duration_s": "long"}
    problems, text = _problems(doc)
    keys = sorted(p.split("`")[1] for p in problems)
    assert keys == ["subject.mass_kg", "trial.duration_s", "trial.sed"]
    assert text.startswith("config: 3 problems:")


def test_lists_check_items_and_length():
    doc = _minimal()
    doc["output"] = {"animation_window_s": [0.0]}
    problems, _ = _problems(doc)
    assert "`output.animation_window_s`" in problems[0] and "2 numbers" in problems[0]
    doc["output"] = {"animation_window_s": [1.0, 0.5]}
    problems, _ = _problems(doc)
    assert "start < end" in problems[0]
    doc["output"] = {"animation_window_s": [0, 1]}
    cfg = load_study_config(doc)
    assert cfg.data["output"]["animation_window_s"] == [0.0, 1.0]


def test_study_kind_must_be_known():
    problems, _ = _problems({"study": {"kind": "walking"}})
    assert "`study.kind`" in problems[0] and "'seated_push'" in problems[0]
    problems, _ = _problems({"subject": {}})
    assert "`study`" in problems[0]


def test_free_form_table_checks_value_types():
    doc = _minimal()
    doc["trial"] = {"markers": {"wrist": "RWRA", "elbow": 3}}
    problems, _ = _problems(doc)
    assert problems == ["`trial.markers.elbow`: expected a string, got 3 (integer)"]


def test_toml_file_errors_name_the_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[study\nkind = 1\n")
    with pytest.raises(ConfigError) as e:
        load_toml(bad)
    assert str(bad) in str(e.value) and "TOML syntax error" in str(e.value)
    with pytest.raises(ConfigError, match="file not found"):
        load_toml(tmp_path / "absent.toml")
    good = tmp_path / "good.toml"
    good.write_text('[study]\nkind = "seated_push"\n[subject]\nmass_kg = 60\nstature_m = 1.6\n')
    assert load_study_config(good).data["subject"]["stature_m"] == 1.6


def test_overrides_are_parsed_as_toml():
    assert parse_override("trial.duration_s=1.5") == (["trial", "duration_s"], 1.5)
    assert parse_override("output.folder=out/a") == (["output", "folder"], "out/a")
    assert parse_override("trial.noise.enabled=false") == (["trial", "noise", "enabled"], False)
    with pytest.raises(ConfigError, match="dotted.key=value"):
        parse_override("trial.seed")
    doc = _minimal()
    out = apply_overrides(doc, ["trial.seed=4", "subject.sex='female'"])
    assert out["trial"]["seed"] == 4 and out["subject"]["sex"] == "female"
    assert "trial" not in doc  # the input is not modified


def test_override_errors_are_validation_errors():
    with pytest.raises(ConfigError, match="`trial.sed`"):
        load_study_config(_minimal(), overrides=["trial.sed=2"])


def test_validate_generic_schema():
    schema = Table({"a": Option(float, 1.0), "b": Table({"c": Option(int)})})
    assert validate({"b": {"c": 2}}, schema) == {"a": 1.0, "b": {"c": 2}}
    with pytest.raises(ConfigError, match="`b.c`: missing required key"):
        validate({}, schema, source="x.toml")
    with pytest.raises(ConfigError, match="`b`: expected a table"):
        validate({"b": 3}, schema)


def test_identify_config_choices_match_the_library():
    """The `jaxbio identify` schema lists choices without importing the JAX code; they must
    stay the ones the parameter map accepts."""
    from jaxbio.cli_identify import SCHEMA
    from jaxbio.identification import params

    ident = SCHEMA.entries["identify"].entries
    assert ident["com_param"].choices == params.COM_PARAMS
    assert ident["inertia"].choices == params.INERTIA_MODES
