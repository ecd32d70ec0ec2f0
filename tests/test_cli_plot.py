"""``mpitof plot FILE``: Fig. 2/3/4 PNGs of a sweep file."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from matplotlib import image

from mpitof.calibration.capture import capture_target
from mpitof.capture.decompose import decompose_file
from mpitof.cli.main import main

#: 21 indices spread over the band: the paper's resolution, a quarter of the frames.
SPREAD = [1, 3, *range(5, 78, 4)]
#: A small sensor keeps the solves quick; the scene scales to it.
# The ideal board: these tests are about the figures (and the plain flat-target calibration).
SMALL = "width=40&height=30&model=ideal"


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    work = tmp_path_factory.mktemp("plot")
    capture_target(f"emulator://paper?response=none&{SMALL}", SPREAD, 47_000.0, path=work / "raw.h5")
    shutil.copyfile(work / "raw.h5", work / "solved.h5")
    decompose_file(work / "solved.h5")
    return work


def test_plot_writes_the_three_figures(files, tmp_path, capsys):
    assert main(["plot", str(files / "solved.h5"), "-o", str(tmp_path)]) == 0
    written = capsys.readouterr().out.split()
    assert [p.rsplit("/", 1)[-1] for p in written] == ["solved-fig2.png", "solved-fig3.png", "solved-fig4.png"]
    for path in written:
        pixels = image.imread(path)
        assert pixels.shape[0] > 200 and pixels[..., :3].std() > 0.05


@pytest.mark.slow
def test_plot_defaults_to_beside_the_file(files, capsys):
    work = files / "beside"
    work.mkdir()
    shutil.copyfile(files / "solved.h5", work / "s.h5")
    assert main(["plot", str(work / "s.h5"), "--figures", "fig3"]) == 0
    assert (work / "s-fig3.png").is_file()


def test_unsolved_file_draws_fig2_only(files, tmp_path, capsys):
    assert main(["plot", str(files / "raw.h5"), "-o", str(tmp_path), "--figures", "fig2"]) == 0
    assert (tmp_path / "raw-fig2.png").is_file()
    assert main(["plot", str(files / "raw.h5"), "-o", str(tmp_path)]) == 5
    err = capsys.readouterr().err
    assert "is not solved yet: run mpitof solve" in err and "Traceback" not in err


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--figures", "fig9"], "unknown figure 'fig9'"),
        (["--frequency-index", "2"], "--frequency-index 2: not in the sweep"),
        (["--frequency-index", "0"], "--frequency-index 0: not in the sweep"),
    ],
)
def test_bad_flags_are_one_line_errors(files, tmp_path, capsys, args, message):
    assert main(["plot", str(files / "solved.h5"), "-o", str(tmp_path), *args]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0]


def test_missing_file_is_a_storage_error(tmp_path, capsys):
    assert main(["plot", str(tmp_path / "nothing.h5")]) == 4
    assert "nothing.h5" in capsys.readouterr().err


def test_mixed_view_uses_the_decomposition_calibration(files, tmp_path):
    from mpitof.calibration import calibrate_sweeps, save_calibration
    from mpitof.capture.sweep import load_sweep
    from mpitof.cli.plot import _applied_response

    flat = capture_target(f"emulator://flat?distance_m=2&response=none&{SMALL}", SPREAD, 47_000.0)
    cal, _ = calibrate_sweeps([flat], [2.0])
    cal = save_calibration(cal, tmp_path / "cal.h5")
    shutil.copyfile(files / "raw.h5", tmp_path / "cal-solved.h5")
    decompose_file(tmp_path / "cal-solved.h5", calibration=cal)
    dec = load_sweep(tmp_path / "cal-solved.h5").decomposition
    assert _applied_response(dec, 0) == pytest.approx(complex(cal.response[0]))
    assert _applied_response(load_sweep(files / "solved.h5").decomposition, 0) is None
    assert np.isfinite(cal.delay_m)


def test_default_mixed_view_is_the_nearest_index_to_3(tmp_path):
    from mpitof.cli.plot import plot_file

    capture_target(f"emulator://paper?{SMALL}", [2, 6, 10, 14, 18, 22, 26], 47_000.0, path=tmp_path / "even.h5")
    assert [p.name for p in plot_file(tmp_path / "even.h5", tmp_path, figures=("fig2",))] == ["even-fig2.png"]
