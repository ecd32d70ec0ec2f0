"""Scenes: loading, overrides, error messages and the layer geometry."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mpitof.emulator.scene import Layer, Region, Scene
from mpitof.emulator.textmap import SUPPORTED_CHARACTERS, text_mask
from mpitof.errors import ConfigError

FLAT_WALL = """\
name = "tmp"
[[layers]]
depth_m = 2.0
reflectance = 0.5
"""


def write(tmp_path: Path, text: str, name: str = "scene.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


# -- loading ------------------------------------------------------------------------


def test_shipped_scenes_are_available_and_load():
    names = Scene.available()
    assert {"paper", "flat"} <= set(names)
    for name in names:
        scene = Scene.load(name)
        assert scene.name == name
        assert (scene.width, scene.height) == (160, 120)


def test_load_by_path(tmp_path):
    path = write(tmp_path, FLAT_WALL)
    assert Scene.load(path).layers[0].depth_m == 2.0
    assert Scene.load(str(path)).name == "tmp"


def test_unknown_scene_name_lists_the_available_ones():
    with pytest.raises(ConfigError) as info:
        Scene.load("no_such_scene")
    message = str(info.value)
    assert "no_such_scene" in message
    assert "paper" in message and "flat" in message


def test_missing_file_is_a_config_error(tmp_path):
    with pytest.raises(ConfigError, match="cannot read"):
        Scene.load(tmp_path / "absent.toml")


def test_toml_syntax_error_gives_the_line(tmp_path):
    path = write(tmp_path, 'name = "bad"\n\n[[layers]]\ndepth_m = = 2.0\n')
    with pytest.raises(ConfigError) as info:
        Scene.load(path)
    message = str(info.value)
    assert str(path) in message
    assert "line 4" in message


def test_unknown_field_names_file_and_field(tmp_path):
    path = write(tmp_path, FLAT_WALL + "colour = 3\n")
    with pytest.raises(ConfigError) as info:
        Scene.load(path)
    message = str(info.value)
    assert str(path) in message
    assert "layers.0.colour" in message
    assert "unknown field" in message


def test_out_of_range_value_names_field_and_range(tmp_path):
    path = write(tmp_path, FLAT_WALL.replace("reflectance = 0.5", "reflectance = 1.5"))
    with pytest.raises(ConfigError) as info:
        Scene.load(path)
    message = str(info.value)
    assert "layers.0.reflectance" in message
    assert "less than or equal to 1" in message
    assert "1.5" in message


def test_missing_required_field(tmp_path):
    path = write(tmp_path, 'name = "tmp"\n[[layers]]\nreflectance = 0.5\n')
    with pytest.raises(ConfigError, match=r"layers\.0\.depth_m.*required field is missing"):
        Scene.load(path)


def test_reflectance_plus_transmittance_above_one_is_rejected(tmp_path):
    path = write(tmp_path, FLAT_WALL + "transmittance = 0.6\n")
    with pytest.raises(ConfigError, match="must not exceed 1"):
        Scene.load(path)


def test_bad_region_is_rejected(tmp_path):
    path = write(tmp_path, FLAT_WALL + "coverage = { x_min = 0.6, x_max = 0.4 }\n")
    with pytest.raises(ConfigError, match="x_min < x_max"):
        Scene.load(path)


def test_unsupported_text_character_is_rejected(tmp_path):
    text = FLAT_WALL + '[layers.text]\ntext = "M@T"\nreflectance = 0.2\n'
    with pytest.raises(ConfigError, match="cannot draw '@'"):
        Scene.load(write(tmp_path, text))


# -- overrides ------------------------------------------------------------------------


def test_flat_distance_override():
    scene = Scene.load("flat", {"distance_m": "2.5"})
    assert scene.layers[0].depth_m == 2.5
    assert Scene.load("flat").layers[0].depth_m == 2.0


def test_dotted_path_overrides():
    scene = Scene.load(
        "paper",
        {"ambient": "0.2", "layers.1.reflectance": "0.3", "sensor.gain_e_per_count": "3"},
    )
    assert scene.ambient == 0.2
    assert scene.layers[1].reflectance == 0.3
    assert scene.sensor is not None and scene.sensor.gain_e_per_count == 3.0


def test_unknown_override_key():
    with pytest.raises(ConfigError) as info:
        Scene.load("flat", {"distance": "2.5"})
    message = str(info.value)
    assert "unknown override key 'distance'" in message
    assert "distance_m" in message


@pytest.mark.parametrize("key", ["layers.0.colour", "layers.7.depth_m", "sensor.nope", ""])
def test_unknown_dotted_override_key(key):
    with pytest.raises(ConfigError, match="unknown override key"):
        Scene.load("flat", {key: "1"})


def test_out_of_range_override_names_the_override():
    with pytest.raises(ConfigError) as info:
        Scene.load("flat", {"distance_m": "-1"})
    message = str(info.value)
    assert "layers.0.depth_m" in message and "'distance_m'" in message
    assert "greater than 0" in message


def test_unparsable_override_value():
    with pytest.raises(ConfigError, match="layers.0.depth_m"):
        Scene.load("flat", {"distance_m": "far"})


# -- geometry ------------------------------------------------------------------------


def test_region_masks_use_pixel_centres():
    left = Region(x_max=0.5).mask(120, 160)
    assert left[:, :80].all() and not left[:, 80:].any()
    box = Region(x_min=0.25, x_max=0.75, y_min=0.5, y_max=1.0).mask(4, 4)
    expected = np.array([[0, 0, 0, 0], [0, 0, 0, 0], [0, 1, 1, 0], [0, 1, 1, 0]], dtype=bool)
    np.testing.assert_array_equal(box, expected)


def test_named_coverage_matches_region():
    layer = Layer(depth_m=1.0, reflectance=0.2, transmittance=0.5, coverage="right_half")
    assert layer.region() == Region(x_min=0.5)


def test_paper_returns_follow_round_trip_transmittance():
    scene = Scene.load("paper")
    depth, gamma, covered = scene.layer_returns()
    np.testing.assert_array_equal(depth, [0.30, 3.68, 8.07])
    sheet, left_sheet, wall = scene.layers
    assert covered[0].all() and covered[2].all()
    assert covered[1][:, :80].all() and not covered[1][:, 80:].any()
    np.testing.assert_allclose(gamma[0], sheet.reflectance)
    np.testing.assert_allclose(gamma[1][:, :80], left_sheet.reflectance * sheet.transmittance**2)
    np.testing.assert_array_equal(gamma[1][:, 80:], 0.0)
    wall_refl = wall.reflectance_map(120, 160)
    t1, t2 = sheet.transmittance**2, left_sheet.transmittance**2
    np.testing.assert_allclose(gamma[2][:, :80], wall_refl[:, :80] * t1 * t2)
    np.testing.assert_allclose(gamma[2][:, 80:], wall_refl[:, 80:] * t1)


def test_layers_are_sorted_by_depth(tmp_path):
    text = """\
name = "two"
[[layers]]
depth_m = 5.0
reflectance = 0.5
[[layers]]
depth_m = 1.0
reflectance = 0.2
transmittance = 0.5
"""
    depth, gamma, _ = Scene.load(write(tmp_path, text)).layer_returns()
    np.testing.assert_array_equal(depth, [1.0, 5.0])
    np.testing.assert_allclose(gamma[:, 0, 0], [0.2, 0.5 * 0.25])


def test_inverse_square_falloff(tmp_path):
    text = FLAT_WALL.replace('name = "tmp"', 'name = "tmp"\nfalloff = "inverse_square"')
    _, gamma, _ = Scene.load(write(tmp_path, text)).layer_returns()
    np.testing.assert_allclose(gamma, 0.5 / 4.0)


# -- text ------------------------------------------------------------------------


def test_text_mask_is_deterministic_and_inked():
    first = text_mask("MIT", height=120, width=160, text_height=0.45)
    second = text_mask("mit", height=120, width=160, text_height=0.45)
    np.testing.assert_array_equal(first, second)
    assert 0.05 < first.mean() < 0.4
    # The glyphs sit in the middle band; the corners are blank.
    assert not first[:20].any() and not first[-20:].any()
    # "I" is a vertical bar through the centre column.
    assert first[40:80, 80].all()


def test_text_mask_of_blank_and_every_character():
    assert not text_mask(" ", height=10, width=10).any()
    mask = text_mask(SUPPORTED_CHARACTERS.strip(), height=70, width=2000, text_height=1.0)
    assert mask.any()


def test_text_mask_rejects_unknown_characters():
    with pytest.raises(ConfigError, match="supported characters"):
        text_mask("Ω", height=10, width=10)
