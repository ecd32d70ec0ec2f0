"""Configuration: precedence, parsing and one-line errors."""

from __future__ import annotations

from pathlib import Path

import pytest

from mpitof.config import (
    DEFAULT_DEVICE_URL,
    Config,
    load_config,
    parse_duration_us,
    parse_frequencies,
)
from mpitof.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]


def write(tmp_path: Path, text: str, name: str = "c.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("spec", "expected"),
    [
        ("77", list(range(1, 78))),
        ("3", [1, 2, 3]),
        ("3:5", [3, 4, 5]),
        ("1,2,5,9", [1, 2, 5, 9]),
        ("9,1, 5", [1, 5, 9]),
        ("1:3,10", [1, 2, 3, 10]),
    ],
)
def test_frequency_specs(spec, expected):
    assert parse_frequencies(spec) == expected


@pytest.mark.parametrize(
    ("spec", "words"),
    [
        ("0", "at least 1"),
        ("-1", "start at 1"),
        ("0,3", "start at 1"),
        ("5:3", "backwards"),
        ("1,1", "twice"),
        ("abc", "cannot read"),
        ("1;2", "cannot read"),
        ("", "empty"),
    ],
)
def test_bad_frequency_specs(spec, words):
    with pytest.raises(ConfigError, match=words):
        parse_frequencies(spec)


def test_frequency_limit_names_range():
    with pytest.raises(ConfigError, match=r"78.*1\.\.77"):
        parse_frequencies("78", max_index=77)
    assert parse_frequencies("77", max_index=77)[-1] == 77


@pytest.mark.parametrize(
    ("text", "us"),
    [("47ms", 47000.0), ("47000us", 47000.0), ("47000", 47000.0), ("0.047s", 47000.0), ("5 µs", 5.0), ("1e3us", 1000.0)],
)
def test_durations(text, us):
    assert parse_duration_us(text) == pytest.approx(us)


@pytest.mark.parametrize("text", ["47 minutes", "ms", "-5ms", "fast"])
def test_bad_durations(text):
    with pytest.raises(ConfigError, match="integration time"):
        parse_duration_us(text)


def test_defaults_without_any_file(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "xdg"))
    cfg = load_config(environ={}, search=False)
    assert cfg == Config()
    assert not cfg.device_configured
    assert cfg.device_url == DEFAULT_DEVICE_URL


def test_shipped_configs_are_valid():
    default = load_config(REPO / "configs" / "default.toml", environ={})
    assert default.device_url.startswith("emulator://paper")
    # default.toml spells out the built-in defaults (except that it names the device).
    assert default.sweep == Config().sweep
    assert default.solver == Config().solver
    assert default.output == Config().output
    lab = load_config(REPO / "configs" / "lab.toml", environ={})
    assert lab.device_url.startswith("usb://")


def test_precedence_flags_over_env_over_file(tmp_path):
    path = write(tmp_path, '[device]\nurl = "emulator://file"\n[sweep]\nfrequencies = "10"\nintegration_time_us = 1000\n')
    env = {"MPITOF_DEVICE": "emulator://env", "MPITOF_INTEGRATION_TIME": "2ms"}
    cfg = load_config(path, environ=env)
    assert cfg.device_url == "emulator://env"
    assert cfg.sweep.integration_time_us == 2000
    assert cfg.sweep.frequencies == "10"
    cfg = load_config(path, environ=env, overrides={"device": {"url": "emulator://flag"}})
    assert cfg.device_url == "emulator://flag"
    assert cfg.sweep.integration_time_us == 2000


def test_search_path_and_env_config(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "xdg"))
    (tmp_path / "xdg" / "mpitof").mkdir(parents=True)
    (tmp_path / "xdg" / "mpitof" / "config.toml").write_text('[sweep]\nfrequencies = "5"\n')
    assert load_config(environ={}).sweep.frequencies == "5"
    write(tmp_path, '[sweep]\nfrequencies = "6"\n', name="mpitof.toml")
    assert load_config(environ={}).sweep.frequencies == "6"
    other = write(tmp_path, '[sweep]\nfrequencies = "7"\n', name="other.toml")
    assert load_config(environ={"MPITOF_CONFIG": str(other)}).sweep.frequencies == "7"


@pytest.mark.parametrize(
    ("text", "pattern"),
    [
        ("[sweep]\nfreqs = 3\n", r"c\.toml: unknown key 'freqs' in \[sweep\]; known keys: auto_exposure, buckets, frequencies"),
        ("[bogus]\nx = 1\n", r"c\.toml: unknown key 'bogus'"),
        ("[sweep]\nintegration_time_us = -3\n", r"c\.toml: sweep\.integration_time_us: .*greater than 0"),
        ("[sweep]\nintegration_time_us = 'long'\n", r"c\.toml: sweep\.integration_time_us: .*number"),
        ("[device]\nretries = 1000\n", r"c\.toml: device\.retries: .*less than or equal to 100"),
        ("[sweep]\nfrequencies = '0:5'\n", r"c\.toml: sweep\.frequencies: .*start at 1"),
        ("[solver]\nmethod = 'magic'\n", r"c\.toml: solver\.method: .*'auto' or 'omp'"),
        ("[output]\nfilename_template = 'x.h5'\n", r"c\.toml: output\.filename_template: .*\{n\}"),
        ("[sweep]\nfrequencies = [1, 2,\n", r"c\.toml: TOML syntax error"),
        ("[sweep]\nfrequencies = \"3\"\nx = = 1\n", r"c\.toml: TOML syntax error: .*line 3"),
    ],
)
def test_bad_config_is_one_line(tmp_path, text, pattern):
    path = write(tmp_path, text)
    with pytest.raises(ConfigError, match=pattern) as info:
        load_config(path, environ={})
    assert "\n" not in str(info.value)


def test_missing_config_file(tmp_path):
    with pytest.raises(ConfigError, match="config file not found"):
        load_config(tmp_path / "nope.toml", environ={})


def test_bad_env_value_names_variable(tmp_path):
    with pytest.raises(ConfigError, match="MPITOF_INTEGRATION_TIME"):
        load_config(environ={"MPITOF_INTEGRATION_TIME": "soon"}, search=False)
    with pytest.raises(ConfigError, match=r"environment .*sweep\.frequencies"):
        load_config(environ={"MPITOF_FREQUENCIES": "0"}, search=False)


def test_frequencies_as_toml_types(tmp_path):
    assert load_config(write(tmp_path, "[sweep]\nfrequencies = 12\n"), environ={}).sweep.frequencies == "12"
    cfg = load_config(write(tmp_path, "[sweep]\nfrequencies = [1, 3, 5]\n"), environ={})
    assert parse_frequencies(cfg.sweep.frequencies) == [1, 3, 5]
