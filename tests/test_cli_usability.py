"""What a new user hit: the README's own example, flags in any order, empty and
non-ASCII values, odd config files and templates, and a fixed emulator seed."""

from __future__ import annotations

import re

import numpy as np
import pytest
from clihelp import REPO, mpitof, one_line_error

from mpitof.capture.sweep import load_sweep
from mpitof.cli.main import main
from mpitof.errors import DeviceError

URL = "emulator://paper?seed=4"


def run_main(capsys, monkeypatch, tmp_path, *argv: str, **env: str) -> tuple[int, str, str]:
    """Run the command in this process (fast); return (code, stdout, the one stderr line)."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "no-config"))
    for name in ("MPITOF_DEVICE", "MPITOF_CONFIG", "MPITOF_FREQUENCIES", "MPITOF_INTEGRATION_TIME",
                 "MPITOF_OUTPUT_DIR", "MPITOF_CALIBRATION"):
        monkeypatch.delenv(name, raising=False)
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    try:
        code = main(list(argv))
    except SystemExit as exc:  # argparse refuses a flag: usage line, then one error line
        code = exc.code
    out, err = capsys.readouterr()
    lines = [line for line in err.splitlines() if line.startswith("mpitof")]  # not the usage text
    lines = [line for line in lines if not line.startswith("mpitof: no device")]
    assert "Traceback" not in err
    assert len(lines) <= 1, err
    return code, out, lines[0] if lines else ""


@pytest.mark.slow
def test_the_readme_example_with_four_frequencies_lowers_k_and_says_so(tmp_path):
    assert "mpitof capture -f 1,2,5,9" in (REPO / "README.md").read_text()
    proc = mpitof("capture", "--no-daemon", "-f", "1,2,5,9", "-q", "-o", "r.h5", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    notices = [line for line in proc.stderr.splitlines() if "decomposing with K=1" in line]
    assert notices == [
        "mpitof: 4 frequencies allow at most 1 path per pixel (K paths need 2K+1 frequencies); "
        "decomposing with K=1 instead of 3"
    ]
    sweep = load_sweep(tmp_path / "r.h5")
    assert sweep.complete and sweep.decomposition is not None
    assert sweep.decomposition["depth"].shape[-1] == 1
    assert "K<=1" in proc.stdout


@pytest.mark.slow
@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["-f", "1,2,5,9", "--max-components", "3"], "--max-components 3 needs at least 7 frequencies (2K+1), the sweep has 4; use --max-components 1"),
        (["-f", "2"], "2 frequencies cannot be decomposed: one path needs 3 (2K+1); add frequencies or pass --no-solve"),
    ],
    ids=["explicit-k", "too-few"],
)
def test_a_k_the_frequencies_cannot_carry_is_refused_before_capturing(tmp_path, args, message):
    proc = mpitof("capture", "--no-daemon", "--device", URL, *args, "-o", "r.h5", cwd=tmp_path)
    assert proc.returncode == 2
    assert message in one_line_error(proc)
    assert not (tmp_path / "r.h5").exists()  # nothing was captured


@pytest.mark.slow
def test_without_solving_any_number_of_frequencies_is_fine(tmp_path):
    proc = mpitof("capture", "--no-daemon", "--device", URL, "-f", "2", "--no-solve", "-q", "-o", "r.h5", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr


@pytest.mark.slow
def test_solve_lowers_or_refuses_k_the_same_way(tmp_path):
    proc = mpitof("capture", "--no-daemon", "--device", URL, "-f", "1,2,5,9", "--no-solve", "-q", "-o", "r.h5", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    proc = mpitof("solve", "r.h5", "-k", "2", cwd=tmp_path)
    assert proc.returncode == 2
    assert "--max-components 2 needs at least 5 frequencies" in one_line_error(proc)
    assert load_sweep(tmp_path / "r.h5").decomposition is None
    proc = mpitof("solve", "r.h5", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "decomposing with K=1 instead of 3" in proc.stderr
    assert load_sweep(tmp_path / "r.h5").decomposition["depth"].shape[-1] == 1


@pytest.mark.slow
def test_resume_checks_k_before_capturing(tmp_path):
    proc = mpitof("capture", "--no-daemon", "--device", URL, "-f", "1,2,5,9", "--no-solve", "-q", "-o", "r.h5", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    # A complete file is refused by the resume itself; K is checked first.
    proc = mpitof("capture", "--no-daemon", "--device", URL, "--resume", "r.h5", "--max-components", "3", cwd=tmp_path)
    assert proc.returncode == 2 and "--max-components 3 needs at least 7" in one_line_error(proc)


@pytest.mark.parametrize(
    "argv",
    [
        ["--config", "c.toml", "info"],
        ["info", "--config", "c.toml"],
        ["--config", "c.toml", "solve", "missing.h5"],
        ["solve", "missing.h5", "--config", "c.toml"],
    ],
    ids=["config-first", "config-after", "solve-config-first", "solve-config-after"],
)
def test_config_is_accepted_before_and_after_the_command(capsys, monkeypatch, tmp_path, argv):
    (tmp_path / "c.toml").write_text('[device]\nurl = "emulator://paper?seed=9"\n[sweep]\nfrequencies = "1:3"\n')
    code, out, err = run_main(capsys, monkeypatch, tmp_path, *argv)
    if "info" in argv:
        assert code == 0, err
        assert "device: emulator://paper?seed=9" in out  # the file's device was used
    else:
        assert code == 4 and "missing.h5" in err


def test_an_explicit_config_given_twice_takes_the_one_after_the_command(capsys, monkeypatch, tmp_path):
    (tmp_path / "a.toml").write_text('[device]\nurl = "emulator://paper?seed=1"\n')
    (tmp_path / "b.toml").write_text('[device]\nurl = "emulator://paper?seed=2"\n')
    code, out, _ = run_main(capsys, monkeypatch, tmp_path, "--config", "a.toml", "info", "--config", "b.toml")
    assert code == 0 and "seed=2" in out


@pytest.mark.parametrize("where", ["before", "after"])
def test_debug_is_accepted_before_and_after_the_command(capsys, monkeypatch, tmp_path, where):
    args = ["info", "--device", "/dev/ttyMPITOF-none"]
    argv = ["--debug", *args] if where == "before" else [*args, "--debug"]
    with pytest.raises(DeviceError, match="ttyMPITOF-none"):  # --debug: the exception itself
        run_main(capsys, monkeypatch, tmp_path, *argv)
    code, _, err = run_main(capsys, monkeypatch, tmp_path, *args)
    assert code == 3 and "ttyMPITOF-none" in err


@pytest.mark.slow
def test_a_bare_integration_time_is_microseconds_and_the_docs_say_so(tmp_path):
    proc = mpitof("capture", "--help", cwd=tmp_path)
    assert "-t 47 is 47 us, not 47 ms" in " ".join(proc.stdout.split())
    assert "`-t 47` is 47 µs" in (REPO / "README.md").read_text()
    proc = mpitof("capture", "--no-daemon", "--device", URL, "-f", "3", "-t", "47", "--no-solve", "-q", "-o", "r.h5", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert load_sweep(tmp_path / "r.h5").integration_time_us.tolist() == [47.0, 47.0, 47.0]


@pytest.mark.parametrize(
    ("args", "env", "message"),
    [
        (["-f", ""], {}, "sweep.frequencies: empty"),
        (["-f", "  "], {}, "sweep.frequencies: empty"),
        ([], {"MPITOF_FREQUENCIES": ""}, "MPITOF_FREQUENCIES is set but empty"),
        ([], {"MPITOF_INTEGRATION_TIME": ""}, "MPITOF_INTEGRATION_TIME is set but empty"),
        ([], {"MPITOF_DEVICE": " "}, "MPITOF_DEVICE is set but empty"),
        ([], {"MPITOF_CONFIG": ""}, "MPITOF_CONFIG is empty"),
        (["-t", ""], {}, "integration time: cannot read ''"),
        (["--device", ""], {}, "device.url: empty device URL"),
        (["--config", ""], {}, "--config is empty"),
        (["--calibration", ""], {}, "--calibration is empty"),
        (["--resume", ""], {}, "--resume is empty"),
    ],
    ids=["f", "f-blank", "env-f", "env-t", "env-device", "env-config", "t", "device", "config", "calibration", "resume"],
)
def test_empty_values_are_refused_never_the_default(capsys, monkeypatch, tmp_path, args, env, message):
    code, _, err = run_main(capsys, monkeypatch, tmp_path, "capture", "--no-daemon", *args, "-o", "r.h5", **env)
    assert code == 2
    assert message in err
    assert not (tmp_path / "r.h5").exists()


def test_an_empty_output_is_refused(capsys, monkeypatch, tmp_path):
    code, _, err = run_main(capsys, monkeypatch, tmp_path, "capture", "--no-daemon", "--device", URL, "-o", "")
    assert code == 2 and "--output is empty" in err
    assert not (tmp_path / "captures").exists()


@pytest.mark.parametrize(
    ("args", "env", "message"),
    [
        (["-f", "٣"], {}, "cannot read '٣'"),
        (["-f", "1:٣"], {}, "cannot read"),
        (["-t", "٤٧ms"], {}, "cannot read '٤٧ms'"),
        (["-t", "4_7ms"], {}, "cannot read '4_7ms'"),
        (["--max-components", "٣"], {}, "expected an integer written in ASCII digits"),
        ([], {"MPITOF_INTEGRATION_TIME": "٤٧ms"}, "MPITOF_INTEGRATION_TIME: integration time: cannot read"),
        (["--device", "emulator://paper?seed=٣"], {}, "emulator option seed='٣': expected an integer"),
        (["--device", "emulator://paper?seed=1_0"], {}, "emulator option seed='1_0': expected an integer"),
    ],
    ids=["f", "f-range", "t", "t-underscore", "k", "env-t", "seed", "seed-underscore"],
)
def test_only_ascii_digits_are_numbers(capsys, monkeypatch, tmp_path, args, env, message):
    code, _, err = run_main(capsys, monkeypatch, tmp_path, "capture", "--no-daemon", *args, "-o", "r.h5", **env)
    assert code == 2
    assert message in err
    assert not (tmp_path / "r.h5").exists()


@pytest.mark.slow
def test_solve_noise_sigma_takes_ascii_only(tmp_path):
    proc = mpitof("solve", "x.h5", "--noise-sigma", "١.٥", cwd=tmp_path)
    assert proc.returncode == 2 and "ASCII digits" in proc.stderr


@pytest.mark.slow
@pytest.mark.parametrize(
    "content",
    [b'[sweep]\nfrequencies = "\xff\xfe"\n', b"\xef\xbb\xbf\x80[device]\n", "[sweep]\nfrequencies = 'ü'\n".encode("latin-1")],
    ids=["invalid-byte", "bad-after-bom", "latin-1"],
)
def test_a_config_that_is_not_utf8_is_one_line(tmp_path, content):
    (tmp_path / "c.toml").write_bytes(content)
    proc = mpitof("info", "--config", "c.toml", cwd=tmp_path)
    assert proc.returncode == 2
    assert re.search(r"c\.toml: not UTF-8 text \(byte 0x[0-9a-f]{2} at offset \d+\)", one_line_error(proc))


@pytest.mark.parametrize(
    ("template", "message"),
    [
        ("{n.__class__}.h5", "bad placeholder {n.__class__}"),
        ("{n.__class__.__init__.__globals__}{n}", "bad placeholder"),
        ("{n[0]}.h5", "bad placeholder {n[0]}"),
        ("{n!r}.h5", "bad placeholder {n!r}"),
        ("{n:099999999d}.h5", "bad format {n:099999999d}"),
        ("{n:040d}.h5", "wider than 12 digits"),
        ("{n:>8}.h5", "bad format {n:>8}"),
        ("{date:%Y}{n}.h5", "{date} takes no format"),
        ("{user}{n}.h5", "bad placeholder {user}"),
        ("{0}{n}.h5", "bad placeholder {0}"),
        ("sweep.h5", "must contain {n}"),
        ("a/{n}.h5", "not a path"),
        ("{n", "bad placeholder"),
        ("x" * 250 + "{n}.h5", "longer than 255 bytes"),
    ],
)
def test_filename_template_takes_only_the_documented_fields(capsys, monkeypatch, tmp_path, template, message):
    (tmp_path / "c.toml").write_text(f"[output]\nfilename_template = {template!r}\n".replace("'", '"'))
    code, _, err = run_main(
        capsys, monkeypatch, tmp_path, "capture", "--no-daemon", "--config", "c.toml", "--device", URL, "-f", "3", "--no-solve"
    )
    assert code == 2
    assert "output.filename_template" in err and message in err


@pytest.mark.slow
def test_documented_templates_still_work(tmp_path):
    (tmp_path / "c.toml").write_text('[output]\nfilename_template = "run-{date}-{n:03d}-{{raw}}.h5"\ndirectory = "out"\n')
    for _ in range(2):
        proc = mpitof("capture", "--no-daemon", "--config", "c.toml", "--device", URL, "-f", "3", "--no-solve", "-q", cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr
    names = sorted(p.name for p in (tmp_path / "out").iterdir())
    assert [re.sub(r"\d{8}", "DATE", n) for n in names] == ["run-DATE-001-{raw}.h5", "run-DATE-002-{raw}.h5"]


@pytest.mark.slow
def test_the_emulator_draws_a_seed_per_run_and_records_it(tmp_path):
    for name in ("a.h5", "b.h5"):
        proc = mpitof("capture", "--no-daemon", "--device", "emulator://paper", "-f", "3", "--no-solve", "-q", "-o", name, cwd=tmp_path)
        assert proc.returncode == 0, proc.stderr
    a, b = load_sweep(tmp_path / "a.h5"), load_sweep(tmp_path / "b.h5")
    seeds = [re.fullmatch(r"emulator://paper\?seed=(\d+)", s.metadata["device"]["url"]).group(1) for s in (a, b)]
    assert seeds[0] != seeds[1]
    assert not np.array_equal(a.raw, b.raw)  # independent noise
    # The recorded URL repeats the run bit for bit.
    proc = mpitof("capture", "--no-daemon", "--device", a.metadata["device"]["url"], "-f", "3", "--no-solve", "-q", "-o", "c.h5", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    c = load_sweep(tmp_path / "c.h5")
    np.testing.assert_array_equal(a.raw, c.raw)
    assert c.metadata["device"]["url"] == a.metadata["device"]["url"]
