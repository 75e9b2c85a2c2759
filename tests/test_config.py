import re
from pathlib import Path

import pytest
from piezo_smc import DEFAULT_CONFIG_TOML, Config, ConfigError

try:
    import tomllib
except ImportError:  # Python < 3.11
    tomllib = None


def test_unknown_key_named():
    text = DEFAULT_CONFIG_TOML.replace("[plant]", "[plant]\nmass_gramm = 3.0", 1)
    with pytest.raises(ConfigError, match="mass_gramm"):
        Config.from_toml(text)


def test_negative_mass_named():
    text = re.sub(r"(?m)^mass_kg = 3.4e-3", "mass_kg = -3.4e-3", DEFAULT_CONFIG_TOML, count=1)
    assert text != DEFAULT_CONFIG_TOML
    with pytest.raises(ConfigError, match=r"plant\.mass_kg"):
        Config.from_toml(text)


def test_not_toml():
    with pytest.raises(ValueError):
        Config.from_toml("this is [ not toml")


def test_load(tmp_path, root):
    cfg = Config.load(root / "configs" / "pst150.toml")
    assert "e1_observer_trapezoid" in cfg.scenario_names()
    with pytest.raises(OSError):
        Config.load(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text(DEFAULT_CONFIG_TOML.replace("[loop]", "[loop]\nspeed = 1", 1))
    with pytest.raises(ConfigError, match="speed"):
        Config.load(bad)


REFERENCE = Path(__file__).resolve().parent.parent / ".." / "shared" / "reference" / "pst150.toml"


@pytest.mark.skipif(not REFERENCE.exists(), reason="no ../shared/reference/pst150.toml")
@pytest.mark.skipif(tomllib is None, reason="needs tomllib (Python >= 3.11)")
def test_rig_matches_reference(root):
    ref = tomllib.loads(REFERENCE.read_text())
    ours = tomllib.loads((root / "configs" / "pst150.toml").read_text())
    compared = []

    def same(ref_value, our_value, key):
        # every number the reference gives must be ours; our extra keys
        # (defaults the reference does not state) are not compared
        if isinstance(ref_value, dict):
            assert isinstance(our_value, dict), key
            for k, v in ref_value.items():
                assert k in our_value, f"{key}.{k} missing from configs/pst150.toml"
                same(v, our_value[k], f"{key}.{k}")
        else:
            assert our_value == ref_value, key
            compared.append(key)

    for table in ("plant", "amplifier", "sensors", "loop", "nominal"):
        same(ref[table], ours[table], table)
    assert "plant.mass_kg" in compared and "loop.sample_time_s" in compared


def test_every_shipped_config_is_valid():
    """Every file in configs/ loads, validates and has the five experiments and the identification."""
    configs = sorted((Path(__file__).resolve().parent.parent / "configs").glob("*.toml"))
    assert len(configs) >= 2
    for path in configs:
        cfg = Config.load(str(path))
        expected = {f"e{i}" for i in range(1, 6)} | {"identification"}
        assert {n.split("_")[0] for n in cfg.scenario_names()} == expected, path
        assert all(r["stable"] for r in cfg.analysis().values()), path
