"""Auto-exposure: the pre-exposure, its choice, its limits, and its place in sweeps,
files, the config and the CLI; the retro-reflective scene it is for."""

from __future__ import annotations

import json
import threading

import h5py
import numpy as np
import pytest

import mpitof
from mpitof.capture.exposure import PEAK_FACTOR, ExposureChoice, auto_exposure, saturated_frames
from mpitof.capture.sweep import load_sweep, resume_sweep
from mpitof.cli.main import main
from mpitof.config import load_config, parse_integration_time
from mpitof.emulator import make_board
from mpitof.emulator.scene import Scene
from mpitof.errors import CaptureInterrupted, ConfigError, SettingError

FULL = 65535
SMALL = "width=32&height=24"
RETRO = f"emulator://retro?seed=3&{SMALL}"  # the real board
ALL = list(range(1, 78))


def frames_at(cam, t_us: float, indices=ALL) -> np.ndarray:
    return np.stack([np.asarray(f.buckets) for f in cam.frames(indices, t_us)])


def brightest_percentile(raw: np.ndarray) -> np.ndarray:
    """(F,) 99.9th percentile of every pixel's brightest bucket, per frame."""
    return np.percentile(raw.max(axis=1).reshape(raw.shape[0], -1), 99.9, axis=1)


# -- the scene ------------------------------------------------------------------------


def test_retro_saturates_at_47ms_and_auto_exposure_spends_no_frame_saturated():
    with mpitof.open_camera(RETRO) as cam:
        fixed = frames_at(cam, 47_000)
        choice = auto_exposure(cam, ALL)
        auto = frames_at(cam, choice.integration_time_us)
    assert saturated_frames(fixed).all()  # the patch clips at every frequency
    assert choice.frames == 2 and choice.pre_exposures[0].integration_time_us == 1.0
    assert not saturated_frames(auto).any()
    assert not (auto >= FULL).any()  # not one bucket clips, at any frequency
    top = brightest_percentile(auto)
    assert top.max() <= 0.8 * FULL  # the target holds at the brightest frequency too
    assert top.max() >= 0.65 * FULL  # and the time is not wastefully short
    assert choice.predicted_counts <= 0.8 * FULL + 1
    assert 10_000 < choice.integration_time_us < 16_000  # the patch is 4x the 47 ms wall


def test_retroreflective_gain_is_range_checked_with_the_field_named():
    with pytest.raises(ConfigError, match=r"layers\.0\.retroreflective_gain.*greater than or equal to 1"):
        Scene.load("retro", {"gain": "0.5"})
    with pytest.raises(ConfigError, match=r"retroreflective_gain.*less than or equal to 100"):
        Scene.load("retro", {"layers.1.retroreflective_gain": "101"})


def test_a_gain_of_one_renders_bit_for_bit_as_a_layer_without_it(tmp_path):
    text = (Scene.scene_directory() / "retro.toml").read_text()
    plain = tmp_path / "plain.toml"
    plain.write_text(text.replace("retroreflective_gain = 4.0\n", "").replace('gain = "layers.0.retroreflective_gain"\n', ""))
    one = make_board("retro", {"seed": "2", "gain": "1", "width": "16", "height": "12"}).sensor
    none = make_board(str(plain), {"seed": "2", "width": "16", "height": "12"}).sensor
    for n in (1, 40):
        a = one.render(n * 793_700.0, 47_000, frequency_index=n)
        b = none.render(n * 793_700.0, 47_000, frequency_index=n)
        assert np.array_equal(a, b)
    four = make_board("retro", {"seed": "2", "width": "16", "height": "12"}).sensor
    _, gamma = four.true_components()
    assert gamma[:, :, 0].max() == pytest.approx(0.6 * 4.0)  # the patch, in front


# -- the choice -----------------------------------------------------------------------


def test_the_dark_offset_is_measured_not_assumed():
    # A black level of 20000 counts: a choice that scaled the counts (offset
    # included) would land well short of the target; one that ignored the offset
    # would clip.
    url = f"emulator://flat?seed=5&{SMALL}&model=ideal&sensor.offset_counts=20000"
    with mpitof.open_camera(url) as cam:
        choice = auto_exposure(cam, [1, 20, 40, 77])
        top = brightest_percentile(frames_at(cam, choice.integration_time_us, [1, 20, 40, 77])).max()
    assert 0.7 * FULL <= top <= 0.8 * FULL
    assert choice.pre_exposures[0].percentile_counts == pytest.approx(20_000, abs=30)


def test_a_probe_that_clips_is_taken_again_shorter():
    url = f"emulator://retro?seed=1&{SMALL}&gain=100"  # the patch 60x a white wall
    with mpitof.open_camera(url) as cam:
        choice = auto_exposure(cam, ALL)
        raw = frames_at(cam, choice.integration_time_us, [1, 2, 3, 30, 77])
    probes = choice.pre_exposures[1:]
    assert probes[0].saturated_fraction > 0.05 and probes[-1].percentile_counts < 0.8 * FULL
    assert [p.integration_time_us for p in probes] == sorted((p.integration_time_us for p in probes), reverse=True)
    assert not (raw >= FULL).any()


def test_a_time_beyond_the_longest_allowed_takes_the_longest_and_says_so():
    with mpitof.open_camera(f"emulator://flat?seed=1&{SMALL}&model=ideal") as cam:
        choice = auto_exposure(cam, [3, 9], longest_us=20_000)
    assert choice.integration_time_us == 20_000
    assert "the longest integration time, 20 ms" in choice.reason
    assert choice.pre_exposures[1].frequency_index == 3  # the plan's lowest frequency


def test_too_bright_even_at_the_shortest_time_is_one_clear_line():
    url = f"emulator://retro?seed=1&{SMALL}&sensor.signal_rate_e_per_s=1e11"
    with mpitof.open_camera(url) as cam, pytest.raises(SettingError) as info:
        auto_exposure(cam, ALL)
    message = str(info.value)
    assert "\n" not in message
    assert "even the shortest integration time, 1 us," in message and "dim the illumination" in message


def test_a_scene_too_dark_to_measure_is_one_clear_line():
    url = f"emulator://flat?seed=1&{SMALL}&reflectance=0&ambient=0"
    with mpitof.open_camera(url) as cam, pytest.raises(SettingError) as info:
        auto_exposure(cam, [1, 2, 3], longest_us=50_000)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith("the scene is too dark to set the exposure: at the longest integration time, 50 ms")
    assert "give the integration time instead" in message


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"target_fraction": 1.2}, "target_fraction must be in (0, 1)"),
        ({"percentile": 10}, "percentile must be in [50, 100]"),
        ({"longest_us": 2e6}, "longest_us 2000000.0 is outside the board's range"),
        ({"max_pre_exposures": 1}, "max_pre_exposures must be an integer in 2..16"),
    ],
)
def test_bad_arguments_are_refused_before_any_frame(kwargs, message):
    with mpitof.open_camera(f"emulator://flat?seed=1&{SMALL}") as cam:
        with pytest.raises(SettingError) as info:
            auto_exposure(cam, [1, 2, 3], **kwargs)
        assert message in str(info.value)
        assert cam.stats.frames == 0
        with pytest.raises(SettingError, match="needs the sweep's frequencies"):
            auto_exposure(cam, [])


def test_eight_buckets_are_bounded_too():
    with mpitof.open_camera(RETRO) as cam:
        cam.set_buckets(8)
        choice = auto_exposure(cam, ALL)
        raw = frames_at(cam, choice.integration_time_us, [1, 2, 5, 11, 23, 40, 77])
    assert raw.shape[1] == 8
    assert brightest_percentile(raw).max() <= 0.8 * FULL
    assert choice.exposure_s == pytest.approx(2 * sum(p.integration_time_us for p in choice.pre_exposures) * 1e-6)


def test_saturated_frames_counts_at_the_percentile():
    raw = np.zeros((3, 4, 10, 100), dtype=np.uint16)
    raw[1, 2, 0, :] = FULL  # 100 of 1000 pixels: 10 %
    raw[2, 0, 0, 0] = FULL  # 1 of 1000: below the 99.9th percentile
    assert saturated_frames(raw).tolist() == [False, True, False]
    assert saturated_frames(raw, percentile=100).tolist() == [False, True, True]
    with pytest.raises(SettingError, match=r"raw must be \(F, N, H, W\)"):
        saturated_frames(raw[0])


def test_the_choice_serialises_to_json():
    with mpitof.open_camera(RETRO) as cam:
        choice = auto_exposure(cam, [5, 6])
    data = json.loads(choice.to_json())
    assert data["integration_time_us"] == choice.integration_time_us
    assert data["frames"] == 2 and data["peak_factor"] == pytest.approx(PEAK_FACTOR)
    assert [p["integration_time_us"] for p in data["pre_exposures"]] == [1.0, 5875.0]
    assert isinstance(choice, ExposureChoice) and choice.full_scale_counts == FULL


# -- sweeps and files -----------------------------------------------------------------


def test_camera_sweep_auto_records_the_choice_and_leaves_the_pre_exposure_out(tmp_path):
    path = tmp_path / "auto.h5"
    with mpitof.open_camera(RETRO) as cam:
        sweep = cam.sweep([1, 5, 9], integration_time_us="auto", path=path)
        frames = cam.stats.frames
    assert len(sweep) == 3 and frames == 5  # 2 pre-exposures + 3 frames of the sweep
    t = sweep.metadata["auto_exposure"]["integration_time_us"]
    loaded = load_sweep(path)
    assert loaded.integration_time_us.tolist() == [t, t, t]
    assert loaded.metadata["auto_exposure"]["reason"] == sweep.metadata["auto_exposure"]["reason"]
    with h5py.File(path, "r") as h5:
        stored = json.loads(h5["entry"].attrs["auto_exposure"])
        assert h5["entry"].attrs["planned_integration_time_us"] == t
    assert stored["pre_exposures"][1]["frequency_index"] == 1
    with mpitof.open_camera(RETRO) as cam, pytest.raises(SettingError, match="a number of microseconds or 'auto'"):
        cam.sweep([1, 2, 3], integration_time_us="fast")


def test_a_resumed_auto_sweep_keeps_its_time_and_its_record(tmp_path):
    path = tmp_path / "r.h5"
    stop = threading.Event()
    with mpitof.open_camera(RETRO) as cam:
        with pytest.raises(CaptureInterrupted):
            cam.sweep([1, 2, 3, 4], integration_time_us="auto", path=path, stop=stop, progress=lambda p: stop.set())
        whole = resume_sweep(cam, path)
    t = whole.metadata["auto_exposure"]["integration_time_us"]
    assert whole.complete and whole.integration_time_us.tolist() == [t] * 4


# -- configuration and CLI ---------------------------------------------------------------


def test_config_auto_and_its_precedence(tmp_path):
    file = tmp_path / "c.toml"
    file.write_text('[sweep]\nintegration_time_us = "auto"\n')
    assert load_config(file, environ={}).sweep.auto_exposure is True
    over = load_config(file, environ={}, overrides={"sweep": {"integration_time_us": 10_000.0, "auto_exposure": False}})
    assert (over.sweep.auto_exposure, over.sweep.integration_time_us) == (False, 10_000.0)
    env = load_config(file, environ={"MPITOF_INTEGRATION_TIME": "2ms"})
    assert (env.sweep.auto_exposure, env.sweep.integration_time_us) == (False, 2000.0)
    assert load_config(None, search=False, environ={"MPITOF_INTEGRATION_TIME": "AUTO"}).sweep.auto_exposure
    assert load_config(None, search=False, environ={}).sweep.auto_exposure is False
    assert parse_integration_time(" auto ") == "auto" and parse_integration_time("47ms") == 47_000.0
    with pytest.raises(ConfigError, match=r"cannot read 'autox'; .*, or auto$"):
        parse_integration_time("autox")


def run_cli(capsys, monkeypatch, tmp_path, *argv: str, **env: str) -> tuple[int, str, str]:
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "no-config"))
    for name in ("MPITOF_DEVICE", "MPITOF_CONFIG", "MPITOF_FREQUENCIES", "MPITOF_INTEGRATION_TIME",
                 "MPITOF_OUTPUT_DIR", "MPITOF_CALIBRATION"):
        monkeypatch.delenv(name, raising=False)
    for name, value in env.items():
        monkeypatch.setenv(name, value)
    code = main(list(argv))
    out, err = capsys.readouterr()
    assert "Traceback" not in err
    return code, out, err


def test_cli_capture_t_auto_writes_the_choice_and_says_it(capsys, monkeypatch, tmp_path):
    code, _, err = run_cli(
        capsys, monkeypatch, tmp_path, "capture", "--no-daemon", "--device", RETRO, "-f", "1,30,77",
        "-t", "auto", "--no-solve", "-q", "-o", "a.h5",
    )
    assert code == 0, err
    lines = [line for line in err.splitlines() if line.startswith("auto-exposure:")]
    assert len(lines) == 1 and "keeps the 99.9th-percentile brightest bucket within 80% of full scale" in lines[0]
    sweep = load_sweep(tmp_path / "a.h5")
    assert sweep.metadata["config"]["sweep"]["auto_exposure"] is True
    assert sweep.integration_time_us[0] == sweep.metadata["auto_exposure"]["integration_time_us"]
    assert not saturated_frames(sweep.raw).any()
    code, out, _ = run_cli(capsys, monkeypatch, tmp_path, "inspect", "a.h5")
    assert code == 0 and "auto-exposure: " + sweep.metadata["auto_exposure"]["reason"] in out
    code, out, _ = run_cli(capsys, monkeypatch, tmp_path, "inspect", "--json", "a.h5")
    assert json.loads(out)["auto_exposure"]["frames"] == 2


def test_cli_a_time_on_the_command_line_beats_auto_in_the_file(capsys, monkeypatch, tmp_path):
    (tmp_path / "c.toml").write_text(f'[device]\nurl = "{RETRO}"\n[sweep]\nintegration_time_us = "auto"\n')
    code, _, err = run_cli(
        capsys, monkeypatch, tmp_path, "capture", "--no-daemon", "--config", "c.toml", "-f", "3",
        "-t", "2ms", "--no-solve", "-q", "-o", "t.h5",
    )
    assert code == 0, err
    sweep = load_sweep(tmp_path / "t.h5")
    assert sweep.integration_time_us.tolist() == [2000.0] * 3 and "auto_exposure" not in sweep.metadata
    assert "auto-exposure" not in err


def test_cli_says_which_frames_still_came_back_saturated(capsys, monkeypatch, tmp_path):
    # A frame at 47 ms on the retro scene, judged by the choice that would have been
    # made: the notice names it, and the frame is kept.
    from mpitof.cli.capture import _report_saturation

    with mpitof.open_camera(RETRO) as cam:
        choice = auto_exposure(cam, [1])
        sweep = cam.sweep([1, 2], integration_time_us=47_000)
    capsys.readouterr()
    _report_saturation(sweep, choice)
    err = capsys.readouterr().err
    assert err.startswith("auto-exposure: 2 of 2 frames came back saturated at the 99.9th percentile (n = 1, 2)")
    assert "they are kept" in err


def test_cli_refusals_are_one_line(capsys, monkeypatch, tmp_path):
    code, _, err = run_cli(
        capsys, monkeypatch, tmp_path, "capture", "--no-daemon", "--device",
        f"emulator://retro?seed=1&{SMALL}&sensor.signal_rate_e_per_s=1e11", "-f", "3", "-t", "auto", "--no-solve", "-q", "-o", "b.h5",
    )
    lines = [line for line in err.splitlines() if line.strip() and not line.startswith("mpitof: no device")]
    assert code == 2 and len(lines) == 1 and "too bright for auto-exposure" in lines[0]
    assert not (tmp_path / "b.h5").exists()  # refused before the file
    code, _, err = run_cli(capsys, monkeypatch, tmp_path, "calibrate", "--distance", "2", "-t", "auto", "-o", "c.h5")
    assert code == 2 and "not auto; give it with -t" in err.strip().splitlines()[-1]


def test_an_adaptive_sweep_with_auto_exposure_spends_no_frame_saturated(tmp_path):
    from mpitof.capture.adaptive import AdaptiveSettings, adaptive_sweep

    settings = AdaptiveSettings(max_frames=9, max_components=1, auto_exposure=True)
    path = tmp_path / "adaptive-auto.h5"
    with mpitof.open_camera(RETRO) as cam:
        result = adaptive_sweep(cam, settings, path=path)
    sweep = load_sweep(path)
    choice = sweep.metadata["auto_exposure"]
    assert sweep.complete and len(sweep) == len(result.sweep) <= 9
    assert set(sweep.integration_time_us) == {choice["integration_time_us"]} and choice["integration_time_us"] < 47_000
    assert sweep.metadata["adaptive"]["settings"]["integration_time_us"] == choice["integration_time_us"]
    assert not saturated_frames(sweep.raw, full_scale=choice["full_scale_counts"], percentile=99.9).any()
    with mpitof.open_camera(RETRO) as cam:  # in memory: the same record
        assert adaptive_sweep(cam, settings).sweep.metadata["auto_exposure"]["integration_time_us"] > 0
