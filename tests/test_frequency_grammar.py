"""The frequency grammar is bounded: it checks every count, index and range before
expanding anything, whatever the text, in the API, the CLI and config files."""

from __future__ import annotations

import tracemalloc

import pytest
from clihelp import mpitof, one_line_error
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mpitof.config import (
    MAX_PROTOCOL_INDEX,
    MAX_SPEC_CHARS,
    SweepConfig,
    frequency_spec_text,
    load_config,
    parse_frequencies,
)
from mpitof.errors import ConfigError

#: The bodies that cost the daemon 1.26 GB, 19 s of CPU, and an OverflowError.
HOSTILE = ["30000000", "1:20000,1:20000", "1:99999999999999999999999999", "9" * 5000, "1:" + "9" * 5000]

# Text drawn from the grammar's own alphabet (so that many examples parse), with
# other characters mixed in: digits of other scripts, signs, blanks.
ALPHABET = st.sampled_from(list("0123456789:,- ") + ["٣", "７", "_", "\t", "x", "１"])
SPECS = st.one_of(
    st.text(ALPHABET, max_size=60),
    st.text(max_size=40),
    st.lists(st.integers(min_value=-(10**30), max_value=10**30), max_size=5).map(
        lambda xs: ",".join(map(str, xs))
    ),
    st.tuples(st.integers(-(10**12), 10**12), st.integers(-(10**12), 10**12)).map(lambda t: f"{t[0]}:{t[1]}"),
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(spec=SPECS, top=st.sampled_from([None, 1, 77, MAX_PROTOCOL_INDEX]))
def test_any_text_parses_or_raises_the_config_error(spec, top):
    try:
        indices = parse_frequencies(spec, max_index=top)
    except ConfigError as exc:
        message = str(exc)
        assert message.startswith("frequencies: ") and "\n" not in message
        assert len(message) < 300  # never echoes a huge input back
        return
    limit = MAX_PROTOCOL_INDEX if top is None else top
    assert indices == sorted(set(indices))
    assert all(1 <= n <= limit for n in indices)
    assert spec.isascii() or not any(ch.isdigit() and not ch.isascii() for ch in spec)


@pytest.mark.parametrize("spec", HOSTILE, ids=lambda s: s if len(s) < 40 else f"{s[:8]}...({len(s)})")
@pytest.mark.parametrize("top", [77, None])
def test_hostile_specs_are_refused_before_anything_is_expanded(spec, top):
    tracemalloc.start()
    try:
        with pytest.raises(ConfigError, match="above .* highest index|out of range|characters long|given twice"):
            parse_frequencies(spec, max_index=top)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    # Expanding 30000000 indices took 1.26 GB; a refusal needs next to nothing.
    assert peak < 1_000_000, peak


def test_overlaps_are_found_without_expanding():
    with pytest.raises(ConfigError, match="index 5 is given twice"):
        parse_frequencies("1:10,5:20", max_index=77)
    with pytest.raises(ConfigError, match="index 20 is given twice"):
        parse_frequencies("20,1:77", max_index=77)
    # The largest legal plan is a full protocol range, expanded once.
    assert len(parse_frequencies(f"1:{MAX_PROTOCOL_INDEX}")) == MAX_PROTOCOL_INDEX
    with pytest.raises(ConfigError, match=f"above the protocol's highest index {MAX_PROTOCOL_INDEX}"):
        parse_frequencies(f"1:{MAX_PROTOCOL_INDEX + 1}")


def test_a_spec_longer_than_the_limit_is_refused():
    spec = ",".join(str(n) for n in range(1, 77)) + "," * MAX_SPEC_CHARS
    with pytest.raises(ConfigError, match="characters long"):
        parse_frequencies(spec)


@pytest.mark.parametrize("spec", ["٣", "１,２", "1:٣", "1_0", "³"])
def test_only_ascii_digits_are_indices(spec):
    with pytest.raises(ConfigError, match="cannot read"):
        parse_frequencies(spec, max_index=77)


@pytest.mark.parametrize(
    ("value", "expected"),
    [
        (77, "77"),
        ([1, 2, 5, 9], "1,2,5,9"),
        ("3:40", "3:40"),
    ],
)
def test_integers_from_toml_and_json_become_text(value, expected):
    assert frequency_spec_text(value) == expected


@pytest.mark.parametrize(
    ("value", "message"),
    [
        (True, "boolean"),
        (3.0, "float"),
        (10**5000, "about 5001 digits"),
        (-(10**40), "about 41 digits"),
        (MAX_PROTOCOL_INDEX + 1, "out of range"),
        ([1, True], "integer indices"),
        ([1, 2.5], "integer indices"),
        ([1, 10**400], "out of range"),
        ({"a": 1}, "dict"),
    ],
    ids=["bool", "float", "huge", "huge-negative", "above-u16", "list-bool", "list-float", "list-huge", "dict"],
)
def test_frequency_spec_text_refuses_what_is_no_spec(value, message):
    with pytest.raises(ValueError, match=message):
        frequency_spec_text(value)
    with pytest.raises(ConfigError, match=message):
        load_config(search=False, environ={}, overrides={"sweep": {"frequencies": value}})


def test_sweep_config_checks_the_grammar():
    assert SweepConfig(frequencies=[3, 4]).frequencies == "3,4"
    with pytest.raises(ValueError, match="above the protocol's highest index"):
        SweepConfig(frequencies="30000000")


@pytest.mark.slow
def test_config_file_with_a_hostile_spec_is_one_line(tmp_path):
    for spec, message in [
        ("30000000", "above the protocol's highest index 65535"),
        ("1:20000,1:20000", "index 1 is given twice"),
        ("1:20000", "above the board's highest index 77"),  # the board's top, at capture
    ]:
        (tmp_path / "c.toml").write_text(f'[sweep]\nfrequencies = "{spec}"\n')
        proc = mpitof("capture", "--no-daemon", "--config", "c.toml", "--device", "emulator://paper?seed=1", cwd=tmp_path)
        assert proc.returncode == 2
        assert message in one_line_error(proc)
    (tmp_path / "big.toml").write_text("[sweep]\nfrequencies = " + "9" * 5000 + "\n")
    proc = mpitof("info", "--config", "big.toml", "--device", "emulator://paper?seed=1", cwd=tmp_path)
    assert proc.returncode == 2
    assert "big.toml: cannot read the TOML" in one_line_error(proc)


@pytest.mark.slow
@pytest.mark.parametrize("spec", ["30000000", "1:20000,1:20000", "1:99999999999999999999999999"])
def test_cli_refuses_hostile_specs_with_one_line(tmp_path, spec):
    proc = mpitof("capture", "--no-daemon", "-f", spec, "--device", "emulator://paper?seed=1", "-o", "x.h5", cwd=tmp_path)
    assert proc.returncode == 2
    assert "highest index" in one_line_error(proc) or "given twice" in one_line_error(proc)
    assert not (tmp_path / "x.h5").exists()
