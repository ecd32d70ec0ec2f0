"""Lens intrinsics: the model, protocol 1.3's lens registers, the config override and
the emulator's perspective rendering (with the layered scenes unchanged bit for bit)."""

from __future__ import annotations

import hashlib
import json
import math

import h5py
import numpy as np
import pytest
from test_roi import ask

import mpitof
from mpitof.config import load_config
from mpitof.constants import SPEED_OF_LIGHT_M_S
from mpitof.driver.lens import Lens, default_lens, parse_lens
from mpitof.emulator import make_board
from mpitof.emulator.scene import Scene
from mpitof.emulator.sensor import SensorModel
from mpitof.errors import ConfigError
from mpitof.protocol import (
    LENS_REGISTERS,
    BoardFlag,
    ErrorCode,
    ErrorReply,
    IdentifyReply,
    PacketType,
    RegisterAddress,
    RegisterValue,
    unpack_float,
)

SMALL = "width=32&height=24"
LENS = Lens(fx=30.0, fy=31.0, cx=15.0, cy=11.0, k1=-0.2, k2=0.05, k3=-0.01)


# -- the model -------------------------------------------------------------------------------


def test_undistort_inverts_distort_over_the_whole_sensor():
    x, y = np.meshgrid(np.linspace(-0.6, 0.6, 25), np.linspace(-0.45, 0.45, 19))
    xd, yd = LENS.distort(x, y)
    xu, yu = LENS.undistort(xd, yd)
    assert np.max(np.abs(xu - x)) < 1e-9 and np.max(np.abs(yu - y)) < 1e-9


def test_rays_are_unit_vectors_and_the_principal_point_looks_along_the_axis():
    lens = Lens(fx=30.0, fy=30.0, cx=15.0, cy=11.0, k1=-0.1)
    rays = lens.rays(32, 24)
    assert rays.shape == (24, 32, 3)
    np.testing.assert_allclose(np.linalg.norm(rays, axis=-1), 1.0, atol=1e-12)
    np.testing.assert_allclose(rays[11, 15], [0.0, 0.0, 1.0], atol=1e-15)
    # A window's pixel (i, j) is the sensor's (x0 + i, y0 + j).
    np.testing.assert_array_equal(lens.rays(8, 6, origin=(10, 4)), rays[4:10, 10:18])
    # Points at range r along a ray: |p| = r, and their Z is r times the ray's z.
    r = np.full((24, 32), 2.0)
    p = lens.points(r)
    np.testing.assert_allclose(np.linalg.norm(p, axis=-1), 2.0)
    np.testing.assert_allclose(p[..., 2] * lens.range_per_depth(32, 24), 2.0)


def test_default_lens_has_a_60_degree_field_and_scales_with_the_sensor():
    full = default_lens(160, 120)
    assert full.fx == full.fy == pytest.approx(80 / math.tan(math.radians(30)))
    assert (full.cx, full.cy) == (79.5, 59.5) and full.k1 < 0
    small = default_lens(32, 24)
    assert small.fx == pytest.approx(full.fx * 32 / 160)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("30,30,15", "3 numbers; give fx,fy,cx,cy"),
        ("30,30,15,11,a", "not all numbers"),
        ("-30,30,15,11", "fx: Input should be greater than 0"),
        ("30,30,15,11,nan", "numbers must be finite"),
    ],
)
def test_a_malformed_lens_is_refused_in_one_line(text, message):
    with pytest.raises(ConfigError, match=message) as refused:
        parse_lens(text, name="--lens")
    assert "\n" not in str(refused.value) and str(refused.value).startswith("--lens")


def test_a_lens_parses_from_text_with_optional_distortion():
    assert parse_lens("30,31,15,11") == Lens(fx=30, fy=31, cx=15, cy=11)
    assert parse_lens("30, 31, 15, 11, -0.2, 0.05, -0.01") == LENS
    assert parse_lens(LENS.to_json()) == LENS


def test_the_config_lens_overrides_and_is_checked(tmp_path):
    good = tmp_path / "good.toml"
    good.write_text("[device]\nlens = { fx = 30.0, fy = 31.0, cx = 15.0, cy = 11.0, k1 = -0.2 }\n")
    assert load_config(good).device.lens == Lens(fx=30, fy=31, cx=15, cy=11, k1=-0.2)
    bad = tmp_path / "bad.toml"
    bad.write_text("[device]\nlens = { fx = 30.0, fy = 31.0, cx = 15.0 }\n")
    with pytest.raises(ConfigError, match=r"device\.lens\.cy"):
        load_config(bad)


# -- protocol 1.3 ------------------------------------------------------------------------------


def test_a_1_3_board_reports_its_lens_in_float32_registers():
    board = make_board("flat", {"seed": "1", "width": "32", "height": "24"})
    info = IdentifyReply.unpack(ask(board, PacketType.IDENTIFY).payload)
    assert info.protocol_minor == 3 and info.flags & BoardFlag.LENS
    values = []
    for seq, address in enumerate(LENS_REGISTERS, start=2):
        reply = ask(board, PacketType.READ_REG, RegisterAddress(address).pack(), seq)
        values.append(unpack_float(RegisterValue.unpack(reply.payload).value))
    expected = default_lens(32, 24)
    np.testing.assert_allclose(values, [getattr(expected, k) for k in ("fx", "fy", "cx", "cy", "k1", "k2", "k3")],
                               rtol=1e-7)


def test_a_1_2_board_has_no_lens_and_the_camera_reports_none():
    board = make_board("flat", {"seed": "1", "firmware": "1.2.0"})
    info = IdentifyReply.unpack(ask(board, PacketType.IDENTIFY).payload)
    assert info.protocol_minor == 2 and not info.flags & BoardFlag.LENS
    reply = ask(board, PacketType.READ_REG, RegisterAddress(LENS_REGISTERS[0]).pack(), 2)
    assert ErrorReply.unpack(reply.payload).code == ErrorCode.BAD_ADDRESS
    with mpitof.open_camera(f"emulator://flat?seed=1&{SMALL}&firmware=1.2.0") as cam:
        assert cam.info.lens is None and "lens" not in cam.device_metadata()


def test_the_camera_reads_the_lens_and_the_sweep_file_records_it(tmp_path):
    with mpitof.open_camera(f"emulator://flat?seed=1&{SMALL}&model=ideal") as cam:
        lens = cam.info.lens
        assert lens is not None and cam.info.protocol_version == "1.3"
        assert lens.fx == pytest.approx(default_lens(32, 24).fx, rel=1e-7)
        cam.sweep(frequencies=[1, 2, 3], integration_time_us=20_000, path=tmp_path / "s.h5")
    sweep = mpitof.load_sweep(tmp_path / "s.h5")
    assert Lens.model_validate(sweep.metadata["device"]["lens"]) == lens


def test_a_board_with_an_unusable_lens_still_captures_and_its_files_say_why(tmp_path, monkeypatch, caplog):
    """An unprogrammed lens (all zeros) must not stop a capture: only exports need it."""
    from mpitof.capture.decompose import decompose_file
    from mpitof.emulator.core import BoardCore
    from mpitof.export import export_file

    monkeypatch.setattr(BoardCore, "lens", lambda self: Lens.model_construct(fx=0.0, fy=0.0, cx=0.0, cy=0.0,
                                                                               k1=0.0, k2=0.0, k3=0.0))
    with mpitof.open_camera(f"emulator://flat?seed=1&{SMALL}&model=ideal") as cam:
        assert cam.info.lens is None and "makes no sense" in cam.info.lens_problem
        cam.sweep(frequencies=[1, 2, 3], integration_time_us=20_000, path=tmp_path / "s.h5")
    assert any("lens" in r.getMessage() for r in caplog.records if r.levelname == "WARNING")
    device = mpitof.load_sweep(tmp_path / "s.h5").metadata["device"]
    assert "lens" not in device and "makes no sense" in device["lens_problem"]
    decompose_file(tmp_path / "s.h5", max_components=1)
    with pytest.raises(ConfigError, match=r"records no lens intrinsics \(its board's lens was unusable\)"):
        export_file(tmp_path / "s.h5", "ply", out=tmp_path / "s.ply")


# -- perspective rendering --------------------------------------------------------------------


def _scene(name: str, **extra) -> Scene:
    return Scene.load(name, {"width": "32", "height": "24", **extra})


def test_a_perspective_plane_gives_each_pixel_the_range_along_its_ray():
    lens = default_lens(32, 24)
    model = SensorModel(_scene("flat-perspective", distance_m="2.5"), lens=lens)
    depth, _ = model.true_components()
    x, y = lens.normalised(32, 24)
    np.testing.assert_allclose(depth[..., 0], 2.5 * np.sqrt(1 + x * x + y * y), rtol=1e-12)
    assert depth[0, 0, 0] > 1.2 * 2.5 and depth[0, 0, 0] == pytest.approx(depth[-1, -1, 0])
    # The analytic phasor's phase follows each pixel's range (up to the board's h(f), common to all).
    f = np.array([3 * 793_700.0])
    z = model.ideal_phasors(f, 47_000.0)[..., 0]
    expected = np.exp(1j * 4 * np.pi * f[0] * depth[..., 0] / SPEED_OF_LIGHT_M_S)
    turn = z / expected
    np.testing.assert_allclose(turn / turn[0, 0], 1.0, atol=1e-9)


def test_a_perspective_window_renders_the_full_frame_s_pixels():
    model = SensorModel(_scene("flat-perspective"))
    full = model.expected_counts(5 * 793_700.0, 47_000.0)
    window = model.expected_counts(5 * 793_700.0, 47_000.0, window=(4, 20, 3, 15))
    np.testing.assert_array_equal(window, full[:, 3:15, 4:20])


def test_the_layered_flat_scene_has_one_range_per_layer():
    depth, _ = SensorModel(_scene("flat")).true_components()
    assert np.all(depth[..., 0] == 2.0)


#: sha256 (first 16 hex digits) of frames 5 and 40 (20 ms) of each shipped layered scene,
#: 32 x 24, seed 1, as rendered before perspective scenes existed.
LAYERED_FRAMES = {
    "corner-ideal": "302ab8ee45692547", "corner-real": "f014db393f77c709",
    "edges-ideal": "98dcdc3b1830186e", "edges-real": "846dc88406a21ca7",
    "flat-ideal": "2d5d6798a0de12cc", "flat-real": "13fc7d9a0820ca33",
    "moving-ideal": "d775e9a20b11b482", "moving-real": "1ec3abf247e73f89",
    "paper-ideal": "d49997cba2661a63", "paper-real": "80380277bc1b6612",
    "retro-ideal": "97c71081af5c40c3", "retro-real": "f2edec16e68ee9a9",
    "small-sheet-ideal": "cb8058fe2d5d715d", "small-sheet-real": "b2750a7969595efe",
}


@pytest.mark.parametrize(
    "key",
    # The realistic board's frames take the same layered path through more of the model: slow subset.
    [pytest.param(k, marks=pytest.mark.slow) if k.endswith("-real") else k for k in sorted(LAYERED_FRAMES)],
)
def test_layered_scenes_render_bit_for_bit_as_before(key):
    name, model = key.rsplit("-", 1)
    with mpitof.open_camera(f"emulator://{name}?seed=1&{SMALL}&model={model}") as cam:
        first = cam.capture_frame(5, integration_time_us=20_000)
        second = cam.capture_frame(40, integration_time_us=20_000)
    digest = hashlib.sha256(first.buckets.tobytes() + second.buckets.tobytes()).hexdigest()[:16]
    assert digest == LAYERED_FRAMES[key]


def test_every_shipped_scene_but_flat_perspective_is_layered():
    geometries = {name: Scene.load(name).geometry for name in Scene.available()}
    assert geometries.pop("flat-perspective") == "perspective"
    assert set(geometries.values()) == {"layered"} and set(geometries) == {k.rsplit("-", 1)[0] for k in LAYERED_FRAMES}


@pytest.mark.parametrize("name", ["corner", "moving", "paper"])
def test_any_scene_renders_in_perspective(name):
    # Interreflection spread (corner), motion (moving) and several layers (paper), per pixel.
    layered = SensorModel(_scene(name))
    perspective = SensorModel(_scene(name, geometry="perspective"))
    f = 7 * 793_700.0
    a = layered.expected_counts(f, 20_000.0)
    b = perspective.expected_counts(f, 20_000.0)
    assert np.all(np.isfinite(b)) and b.shape == a.shape and not np.array_equal(a, b)
    frame = perspective.render(f, 20_000.0, frequency_index=7, time_s=1.0)
    assert frame.shape == a.shape
    depth, _ = perspective.true_components()
    corner, centre = depth[0, 0], depth[12, 16]
    covered = np.isfinite(corner) & np.isfinite(centre)
    assert np.all(corner[covered] > centre[covered])


def test_a_replayed_sweep_reports_the_recorded_lens(tmp_path):
    path = tmp_path / "s.h5"
    with mpitof.open_camera(f"emulator://flat?seed=1&{SMALL}&model=ideal") as cam:
        cam.sweep(frequencies=[1, 2, 3], integration_time_us=20_000, path=path)
    with h5py.File(path, "r+") as h5:  # as if another board's lens had been recorded
        device = json.loads(h5["entry"].attrs["device"])
        device["lens"] = LENS.to_json()
        h5["entry"].attrs["device"] = json.dumps(device)
    with mpitof.open_camera(f"replay://{path}") as cam:
        lens = cam.info.lens
    assert lens is not None
    np.testing.assert_allclose(list(lens.to_json().values()), list(LENS.to_json().values()), rtol=1e-7)


def test_a_live_scene_change_keeps_the_sensor_s_lens():
    """A perspective scene set live is seen through the lens the board has (and reports)."""
    lens = Lens(fx=20.0, fy=22.0, cx=14.0, cy=12.5, k1=-0.3)
    model = SensorModel(_scene("flat-perspective", distance_m="2.5"), lens=lens)
    before, _ = model.true_components()
    model.set_scene(_scene("flat-perspective", distance_m="2.5"))
    after, _ = model.true_components()
    np.testing.assert_array_equal(after, before)
    assert model.lens == lens
