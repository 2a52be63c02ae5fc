"""Settings (`tuning.config`): one source of defaults, validation naming the key."""

import os

import pytest
from conftest import tiny

from flexarm_jax.tuning import ConfigError, config_from_dict, load_config
from flexarm_jax.tuning.config import SECTIONS, default_settings
from flexarm_jax.tuning.targets import default_targets

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def test_the_defaults_are_the_packaged_toml_and_optimize_default_toml_is_that_file():
    path = os.path.join(ROOT, "optimize", "default.toml")
    packaged = os.path.join(ROOT, "flexarm_jax", "tuning", "default.toml")
    assert os.path.samefile(path, packaged)  # one file, not a copy
    assert load_config(path).to_dict() == load_config().to_dict() == config_from_dict({}).to_dict()
    # every setting has its default there (the dataclasses have none of their own)
    for name, cls in SECTIONS.items():
        assert set(default_settings()[name]) == {f for f in cls.__dataclass_fields__}, name
    keys = sum(len(v) if isinstance(v, dict) else 1 for k, v in default_settings().items())
    assert keys <= 40
    assert config_from_dict({}).targets == default_targets()


def test_settings_round_trip_through_their_dict():
    cfg = tiny(gains={"sm-adrc": {"ratios": {"lam": "wo"}, "initial": {"eta": 2.0}}})
    again = config_from_dict(cfg.to_dict())
    assert again == cfg and again.gains["sm-adrc"] == cfg.gains["sm-adrc"]


def test_the_judges_grid_spans_the_benchmarks_mass_ratios():
    assert config_from_dict({}).grid_range == (0.1, 18.0)
    assert tiny().grid_range == (0.5, 4.0)


@pytest.mark.parametrize(
    ("data", "message"),
    [
        ({"screen": {"candidates": 0}}, "[screen] candidates must be an integer in [1"),
        ({"polish": {"sigma": -1.0}}, "[polish] sigma must be a finite number in [0"),
        ({"polish": {"steps": 1.5}}, "[polish] steps must be an integer in [0"),
        ({"judge": {"substeps": [50, "x"]}}, "[judge] substeps must be an integer"),
        ({"judge": {"substeps": []}}, "[judge] substeps must list at least one"),
        ({"benchmark": {"varying_mass": 1}}, "[benchmark] varying_mass must be true or false"),
        ({"benchmark": {"realism": ["wind"]}}, "[benchmark] realism: each must be one of"),
        ({"targets": ["pid", "lqr"]}, "targets: each must be one of"),
        ({"targets": ["pid", "pid"]}, "targets must not repeat an entry"),
        ({"targets": []}, "targets must name at least one"),
        ({"gains": {"sm-adrc": {"free": ["eps"]}}}, "unknown gain 'eps'"),
        ({"gains": {"pid": {"bounds": {"kp": [2.0, 1.0]}}}}, "bounds.kp must be [lo, hi]"),
        ({"gains": {"pid": {"initial": {"kp": -1}}}}, "initial.kp must be a finite number > 0"),
        ({"gains": {"lqr": {}}}, "[gains]: unknown target 'lqr'"),
        ({"gains": {"sm-adrc": {"ratios": {"lam": "x"}}}}, "ratios: unknown gain 'x'"),
        ({"gains": {"sm-adrc": {"ratios": {"lam": 2}}}}, 'ratios must be a table gain = "'),
        (
            {"gains": {"sm-adrc": {"ratios": {"lam": "wo", "wo": "wc"}}}},
            "both gains must be free, and wo not itself a ratio",
        ),
        ({"gains": {"sm-adrc": {"ratios": {"bhat": "wo"}}}}, "no box for the product; give"),
        ({"gains": {"sm-adrc": {"bounds": {"lam": [1e-4, 0.1]}}}}, "bounds.lam: sm-adrc tunes"),
        ({"gains": {"sm-adrc-bl": {"free": ["wc", "wo"]}}}, "free must include eps"),
        ({"continuation": {"eps": [5.0]}}, "[continuation] eps must lie in"),
        ({"verify": {}}, "unknown key 'verify'"),
        ({"polish": {"mode": "reverse"}}, "[polish]: unknown key 'mode'"),
        ({"benchmark": {"plant": "two-mode"}}, "[benchmark] plant must be one of flexible-link"),
    ],
)
def test_bad_settings_give_clear_errors(data, message):
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("(", r"\(")):
        config_from_dict(data)


def test_a_config_file_overrides_some_keys(tmp_path):
    path = tmp_path / "my.toml"
    path.write_text("seed = 4\n[polish]\nsteps = 3\n")
    cfg = load_config(str(path), overrides={"polish": {"copies": 5}})
    assert (cfg.seed, cfg.polish.steps, cfg.polish.copies) == (4, 3, 5)
    assert cfg.polish.sigma == default_settings()["polish"]["sigma"]
    with pytest.raises(ConfigError, match="no such file"):
        load_config(str(tmp_path / "missing.toml"))
    (tmp_path / "bad.toml").write_text("[polish\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(str(tmp_path / "bad.toml"))
