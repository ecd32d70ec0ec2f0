"""assign_layers: the scene's surfaces across pixels, not each pixel's depth rank."""

from __future__ import annotations

import numpy as np
import pytest

from mpitof.solver.layers import assign_layers

H, W = 24, 32


def paper_like(seed: int = 0):
    """(K, H, W) maps of the paper's scene: sheet everywhere, left sheet on the left,
    the wall everywhere (half as bright in a block of "lettering"), plus weak ghosts
    at scattered depths in a tenth of the pixels."""
    rng = np.random.default_rng(seed)
    depth = np.full((4, H, W), np.nan)
    amp = np.full((4, H, W), np.nan)
    left = np.zeros((H, W), bool)
    left[:, : W // 2] = True
    letters = np.zeros((H, W), bool)
    letters[8:16, 6:26] = True
    depth[0] = 0.30 + rng.normal(0, 0.002, (H, W))
    amp[0] = 2500.0
    depth[1] = np.where(left, 3.68 + rng.normal(0, 0.002, (H, W)), np.nan)
    amp[1] = np.where(left, 1700.0, np.nan)
    depth[2] = 8.07 + rng.normal(0, 0.002, (H, W))
    amp[2] = np.where(left, 1600.0, 4400.0) * np.where(letters, 0.5, 1.0)
    ghosts = rng.random((H, W)) < 0.1
    depth[3] = np.where(ghosts, rng.uniform(10, 90, (H, W)), np.nan)
    amp[3] = np.where(ghosts, 60.0, np.nan)
    order = np.argsort(depth, axis=0)  # the solver's order: nearest first, absent (NaN) last
    depth, amp = np.take_along_axis(depth, order, 0), np.take_along_axis(amp, order, 0)
    std = np.where(np.isfinite(depth), 0.002, np.nan)
    return depth, amp, std, left, ghosts


def test_paper_like_maps_give_three_layers_and_leave_ghosts_out():
    depth, amp, std, left, ghosts = paper_like()
    layers = assign_layers(depth, amp, std)
    assert layers.count == 3
    np.testing.assert_allclose(layers.centre_m, [0.30, 3.68, 8.07], atol=0.005)
    assert [layers.label(i) for i in range(3)] == ["layer 1: 0.30 m", "layer 2: 3.68 m", "layer 3: 8.07 m"]
    # The wall is one layer over both halves and the lettering, the left sheet only on the left.
    assert np.isfinite(layers.depth[2]).all() and np.isfinite(layers.depth[0]).all()
    assert np.array_equal(np.isfinite(layers.depth[1]), left)
    # In the solver's per-pixel ranking the wall is path 3 on the left and path 2 on the right.
    assert set(np.unique(layers.component[2])) == {1, 2}
    assert np.array_equal(layers.unassigned, ghosts.astype(np.int16))
    assert np.all(layers.depth_std[np.isfinite(layers.depth)] == 0.002)
    lo, hi = layers.depth_range(1)
    assert 3.6 < lo < 3.68 < hi < 3.76


def test_a_slanted_surface_stays_one_layer():
    ramp = np.linspace(2.0, 3.5, W)[None, None, :].repeat(H, axis=1)
    amp = np.full_like(ramp, 1000.0)
    layers = assign_layers(ramp, amp, np.full_like(ramp, 0.003))
    assert layers.count == 1 and np.isfinite(layers.depth[0]).all()
    assert layers.depth_range(0)[0] < 2.0 and layers.depth_range(0)[1] > 3.5


def test_a_weak_echo_behind_every_pixel_is_not_a_layer():
    depth = np.stack([np.full((H, W), 2.0), np.full((H, W), 6.0)])
    amp = np.stack([np.full((H, W), 1000.0), np.full((H, W), 50.0)])  # 5 % of the wall, everywhere
    layers = assign_layers(depth, amp)
    assert layers.count == 1 and int(layers.unassigned.sum()) == H * W


def test_no_paths_and_bad_shapes():
    empty = np.full((2, H, W), np.nan)
    layers = assign_layers(empty, empty)
    assert layers.count == 0 and layers.depth.shape == (0, H, W) and not layers.unassigned.any()
    with pytest.raises(ValueError, match=r"\(K, H, W\)"):
        assign_layers(np.zeros((H, W)), np.zeros((H, W)))
    with pytest.raises(ValueError, match="depth_std must be"):
        assign_layers(empty, empty, np.zeros((1, H, W)))


@pytest.fixture(scope="module")
def emulated(tmp_path_factory):
    """Small ideal-board sweeps of the paper and small-sheet scenes, without the board's delay."""
    from mpitof.calibration.capture import capture_target
    from mpitof.capture.decompose import decompose_file

    work = tmp_path_factory.mktemp("layers")
    spread = [1, 3, *range(5, 78, 4)]
    for scene in ("paper", "small-sheet"):
        capture_target(f"emulator://{scene}?response=none&width=40&height=30&model=ideal&seed=3", spread, 47_000.0,
                       path=work / f"{scene}.h5")
        decompose_file(work / f"{scene}.h5")
    return work


def _layers(path):
    from mpitof.capture.reader import load_sweep
    from mpitof.plots import layers_of

    dec = load_sweep(path).decomposition
    return layers_of(dec["depth"], dec["amplitude"], dec["depth_std"])


def test_emulated_paper_scene_has_its_three_layers(emulated):
    layers = _layers(emulated / "paper.h5")
    np.testing.assert_allclose(layers.centre_m, [0.30, 3.68, 8.07], atol=0.01)
    wall = np.isfinite(layers.depth[2])
    assert wall.all()  # the lettering and both halves
    left_sheet = np.isfinite(layers.depth[1])
    assert left_sheet[:, :20].all() and not left_sheet[:, 20:].any()


def test_emulated_small_sheet_has_two_layers(emulated):
    layers = _layers(emulated / "small-sheet.h5")
    np.testing.assert_allclose(layers.centre_m, [1.20, 4.50], atol=0.01)
    assert layers.pixels(1) == 40 * 30 and 0 < layers.pixels(0) < 40 * 30 // 2


@pytest.mark.slow
@pytest.mark.parametrize("scene", ["paper", "small-sheet", "corner", "edges", "moving", "retro", "flat"])
def test_realistic_board_calibrated_and_not(scene, realistic):
    """The realistic board, phase-step calibrated: the scene's surfaces; uncalibrated, its
    response's scattered ghosts (up to seven candidate runs) are not layers."""
    expected = {"paper": [0.30, 3.68, 8.07], "small-sheet": [1.20, 4.50], "corner": None, "edges": [1.20, 3.00],
                "moving": None, "retro": [3.00], "flat": [2.00]}[scene]
    calibrated = _layers(realistic / f"{scene}-cal.h5")
    if expected is not None:
        np.testing.assert_allclose(calibrated.centre_m, expected, atol=0.02)
    elif scene == "corner":  # two walls meeting at 2.45 m, steps of 0.15 m: one slanted surface
        assert calibrated.count == 1 and calibrated.pixels(0) == 40 * 30
    else:  # moving: the board over the right half moves during the sweep, the wall is still
        assert calibrated.count == 2 and abs(calibrated.centre_m[1] - 5.0) < 0.02
    raw = _layers(realistic / f"{scene}-raw.h5")
    # Uncalibrated, every layer is offset by the board's delay (about 18.5 m), and only
    # contiguous surfaces are layers: at most one echo of the board's response beside them.
    assert 1 <= raw.count <= (len(expected) if expected else 2) + 1
    assert raw.centre_m.min() > 18.0


@pytest.fixture(scope="module")
def realistic(tmp_path_factory):
    import shutil

    from mpitof.calibration import PhaseStepFrames, calibrate_phase_steps, calibrate_sweeps, save_calibration
    from mpitof.calibration.capture import capture_calibration, capture_target
    from mpitof.calibration.phasestep import DEFAULT_PHASE_STEPS
    from mpitof.capture.decompose import decompose_file

    work = tmp_path_factory.mktemp("layers-real")
    spread = [1, 3, *range(5, 78, 4)]
    small = "width=40&height=30&seed=5"
    flat = capture_calibration(f"emulator://flat?distance_m=2&{small}", spread, 47_000.0, phase_steps=DEFAULT_PHASE_STEPS)
    cal, _ = calibrate_phase_steps(flat, 2.0) if isinstance(flat, PhaseStepFrames) else calibrate_sweeps([flat], [2.0])
    cal = save_calibration(cal, work / "cal.h5")
    for scene in ("paper", "small-sheet", "corner", "edges", "moving", "retro", "flat"):
        capture_target(f"emulator://{scene}?{small}", spread, 47_000.0, path=work / f"{scene}-raw.h5")
        shutil.copyfile(work / f"{scene}-raw.h5", work / f"{scene}-cal.h5")
        decompose_file(work / f"{scene}-raw.h5")
        decompose_file(work / f"{scene}-cal.h5", calibration=cal)
    return work


def test_a_mostly_misfit_layer_says_so_in_its_label():
    depth, amp, std, left, _ = paper_like()
    layers = assign_layers(depth, amp, std, misfit=~left)  # the right half does not fit (motion, say)
    np.testing.assert_allclose(layers.misfit_share, [0.5, 0.0, 0.5])
    assert [layers.label(i) for i in range(3)] == [
        "layer 1: 0.30 m (misfit)", "layer 2: 3.68 m", "layer 3: 8.07 m (misfit)"
    ]
    with pytest.raises(ValueError, match="misfit must be"):
        assign_layers(depth, amp, misfit=np.zeros((2, 2), bool))


def test_surfaces_closer_than_the_std_based_gap_stay_apart():
    """Three surfaces 2 m apart, whose paths have a large depth_std (a short sweep): the
    gap (GAP_STDS times the median std, here 3.2 m) would merge them into one run, in
    which every pixel has three paths.  One surface gives a pixel one path, so such a
    run is several surfaces and is split where its depths are furthest apart."""
    rng = np.random.default_rng(7)
    depth = np.stack([np.full((H, W), d) + rng.normal(0, 0.15, (H, W)) for d in (18.0, 20.0, 22.0)])
    amp = np.stack([np.full((H, W), a) for a in (900.0, 1100.0, 1000.0)])
    std = np.full_like(depth, 0.4)
    layers = assign_layers(depth, amp, std)
    assert layers.count == 3
    np.testing.assert_allclose(layers.centre_m, [18.0, 20.0, 22.0], atol=0.05)
    assert [layers.pixels(i) for i in range(3)] == [H * W] * 3
    assert int(layers.unassigned.sum()) == 0
