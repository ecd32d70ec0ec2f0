"""The emulated camera: a byte-level FPGA board with a sensor-physics model behind it.

:func:`make_board` builds one from a URL's host part and query string, e.g.
``emulator://paper?seed=1&realtime=1&faults=flip:0.01,reset_at:30``.

Options (all given as text, as in a URL query):

``seed``
    integer >= 0: seeds the sensor noise and the board's boot identifiers; the
    fault positions too unless ``fault_seed`` is given.  Without it a seed is
    drawn at random (so that repeated sweeps have independent noise, as a real
    sensor's do), and the board's ``seed`` attribute says which: device URLs then
    carry it (``emulator://paper?seed=N``), so files and ``mpitof info`` record it.
``realtime``
    ``0`` (default: a simulated clock, exposures cost no wall-clock time) or ``1``
    (a 47 ms exposure takes 47 ms).
``faults``
    a fault spec, ``kind:value,...`` (see :mod:`mpitof.emulator.faults`).
``fault_seed``
    integer >= 0: seed of the fault positions (default: ``seed``).
``serial``
    the serial number IDENTIFY reports (ASCII, at most 16 characters; default
    ``EMU-00000001``).  Emulator serial numbers start with ``EMU``.
``response``
    ``none`` for an ideal camera (no cable offset, no roll-off, no PLL phase
    errors), ``default`` for the board's system response: the design cable offset
    (18.56 m) and roll-off, and PLL phase errors seeded by the serial number.
``model``
    ``ideal`` or ``real`` (default: ``DEFAULT_BOARD_MODEL`` of
    :mod:`mpitof.emulator.board_model`, ``ideal`` for now).  ``ideal`` is the
    sinusoidal correlation, no fixed pattern, no thermal drift and a linear ADC,
    bit-identical to earlier releases; ``real`` is ``correlation=square``,
    ``fixed_pattern=on`` and ``adc=real``.  The three options below override the
    model's piece by piece.
``correlation``
    ``sine`` (the ideal sinusoidal correlation) or ``square``: square
    laser drive and reference, a triangle correlation whose odd harmonics the
    board's band limit (two first-order stages, corner 50..70 MHz seeded by the
    serial number) cuts as the frequency rises; every bucket samples them, so
    each path brings aliased copies at -3x and +5x its phase
    (:mod:`mpitof.emulator.waveform`).  The host never reads the coefficients;
    benchmarks and tests take the truth from
    ``CorrelationWaveform.for_board(serial, "square")``.
``fixed_pattern``
    ``on`` or ``off``: each pixel's delay (a tilt and bowl of 1..3 cm across the
    array plus 1 mm of white), gain (1 % rms), offset (3 counts rms) and tap
    mismatch (1 % rms), and the drift of the delay with the board temperature
    (1.5..3 mm per degree C from 30 C, at the temperature the frame header
    reports), all seeded by the serial number (:mod:`mpitof.emulator.fixed_pattern`;
    the truth is ``FixedPattern.for_board(serial, height, width)`` and
    ``board.sensor.fixed_pattern``).
``adc``
    ``linear`` or ``real``: from ``ADC_LINEAR_LIMIT_COUNTS`` (54000, exported by
    :mod:`mpitof.emulator.sensor`) the ADC bends smoothly so that full scale
    reads 1..2 % low (:mod:`mpitof.emulator.adc`).
``warmup_s``
    a number of seconds > 0 (default 900): the time constant of the board's
    warm-up from 30 to 36 degrees C after power-on, which the frame headers
    report and the fixed pattern's delay follows.  A small value (e.g.
    ``warmup_s=2``) spans the warm-up within a short simulated run.
``chunk_bytes``
    frame bytes per READ_CHUNK reply, even, 1024..61428 (default 19200).
``firmware``
    the firmware version IDENTIFY reports, ``MAJOR.MINOR.PATCH`` (default 1.3.0);
    ``1.1.x`` is a protocol 1.1 board (no readout window), ``1.0.x`` a protocol
    1.0 board (no phase shift, 4 buckets only, no readout window).

Every other option is a scene override, passed to
:meth:`mpitof.emulator.scene.Scene.load`: a name from the scene's ``[parameters]``
table (the paper scene has ``sheet_distance_m``, ``left_sheet_distance_m``,
``wall_distance_m``) or a dotted path into the scene such as ``ambient`` or
``layers.0.depth_m``.
"""

from __future__ import annotations

import secrets

from mpitof.config import ascii_float, ascii_int
from mpitof.emulator.board import Board
from mpitof.emulator.clock import RealTimeClock, SimulatedClock
from mpitof.emulator.faults import FaultPlan, FaultyLink
from mpitof.errors import ConfigError, SettingError

__all__ = [
    "BOARD_OPTIONS",
    "Board",
    "FaultPlan",
    "FaultyLink",
    "RealTimeClock",
    "SimulatedClock",
    "draw_seed",
    "make_board",
    "seed_of",
]

#: The options :func:`make_board` understands besides scene overrides.
BOARD_OPTIONS = (
    "seed",
    "realtime",
    "faults",
    "fault_seed",
    "serial",
    "response",
    "model",
    "correlation",
    "fixed_pattern",
    "adc",
    "warmup_s",
    "chunk_bytes",
    "firmware",
)


def make_board(
    scene: str = "paper",
    options: dict[str, str] | None = None,
    *,
    disconnect_capable: bool = False,
) -> Board | FaultyLink:
    """Build an emulated board from a scene name and URL-style options.

    Parameters
    ----------
    scene : str
        Name of a shipped scene (``configs/scenes/<name>.toml``) or a path to one.
    options : dict of str to str, optional
        The options of the module docstring: among them ``model=ideal|real``
        (default ``DEFAULT_BOARD_MODEL``) and its overrides ``correlation``,
        ``fixed_pattern`` and ``adc``, and ``warmup_s``, the time constant of the
        board's warm-up (900 s; a small value spans it in a short simulated run).
    disconnect_capable : bool, optional
        True when the caller's transport sets ``on_disconnect`` on the returned
        link (the emulator+usb path); only then is a ``disconnect_at`` fault allowed.

    Returns
    -------
    Board or FaultyLink
        The board, or a :class:`FaultyLink` in front of it when ``faults`` asks
        for any.

    Raises
    ------
    ConfigError
        If an option is unknown (the message names it and lists the valid ones), a
        value is malformed or out of range, the scene cannot be loaded, or a
        disconnect fault is asked for without ``disconnect_capable``.
    """
    from mpitof.emulator.board_model import ADC_MODELS, BOARD_MODELS, DEFAULT_BOARD_MODEL, SWITCHES, BoardPhysics
    from mpitof.emulator.core import WARMUP_TIME_CONSTANT_S
    from mpitof.emulator.response import SystemResponse
    from mpitof.emulator.scene import Scene
    from mpitof.emulator.sensor import SensorModel
    from mpitof.emulator.waveform import CORRELATIONS

    options = dict(options or {})
    ours = {key: options.pop(key) for key in BOARD_OPTIONS if key in options}
    base = Scene.load(scene)
    unknown = [key for key in options if not _is_scene_key(base, key)]
    if unknown:
        parameters = ", ".join(sorted(base.parameters)) or "(none)"
        raise ConfigError(
            f"unknown emulator option{'s' if len(unknown) > 1 else ''} "
            f"{', '.join(repr(k) for k in unknown)}; valid options: {', '.join(BOARD_OPTIONS)}, "
            f"or a scene override: one of this scene's parameters ({parameters}) or a "
            "dotted path such as layers.0.depth_m"
        )
    loaded = Scene.load(scene, options) if options else base

    seed = _integer(ours, "seed", None)
    if seed is None:
        seed = draw_seed()
    fault_seed = _integer(ours, "fault_seed", seed)
    chunk_bytes = _integer(ours, "chunk_bytes", 19_200)
    realtime = _choice(ours, "realtime", ("0", "1"), "0") == "1"
    response_choice = _choice(ours, "response", ("default", "none"), "default")
    model = BoardPhysics.of_model(_choice(ours, "model", BOARD_MODELS, DEFAULT_BOARD_MODEL))
    physics = BoardPhysics(
        correlation=_choice(ours, "correlation", CORRELATIONS, model.correlation),  # type: ignore[arg-type]
        fixed_pattern=_choice(ours, "fixed_pattern", SWITCHES, "on" if model.fixed_pattern else "off") == "on",
        adc=_choice(ours, "adc", ADC_MODELS, model.adc),  # type: ignore[arg-type]
    )
    warmup_s = _positive(ours, "warmup_s", WARMUP_TIME_CONSTANT_S)
    firmware = _firmware(ours.get("firmware", "1.3.0"))
    serial = ours.get("serial", "EMU-00000001")
    # The hidden response is the board's (its serial number seeds the PLL errors),
    # never the scene's: one calibration serves every scene on the same board.
    response = SystemResponse.none() if response_choice == "none" else SystemResponse.for_board(serial)

    try:
        # Like the response, the waveform, the fixed pattern and the ADC are the board's.
        parts = physics.parts(serial, loaded.height, loaded.width)
        sensor = SensorModel(loaded, seed=seed, response=response, **parts)
        board = Board(
            sensor,
            clock=RealTimeClock() if realtime else SimulatedClock(),
            seed=seed,
            serial_number=serial,
            firmware_version=firmware,
            chunk_size_bytes=chunk_bytes,
            warmup_time_constant_s=warmup_s,
        )
    except SettingError as exc:
        raise ConfigError(f"emulator options: {exc}") from exc
    plan = FaultPlan.parse(ours.get("faults", ""))
    if plan == FaultPlan():
        return board
    return FaultyLink(board, plan, fault_seed, disconnect_capable=disconnect_capable)


def _is_scene_key(scene, key: str) -> bool:  # noqa: ANN001 - a Scene
    if key in scene.parameters:
        return True
    head = key.split(".", 1)[0]
    return head in type(scene).model_fields and head != "parameters"


#: Seeds drawn when none is given lie in 0..SEED_RANGE-1.
SEED_RANGE = 2**31


def draw_seed() -> int:
    """A fresh random seed for an emulated board given none."""
    return secrets.randbelow(SEED_RANGE)


def seed_of(link: Board | FaultyLink) -> int:
    """The seed of the board behind ``link`` (what ``make_board`` used or drew)."""
    board = link.board if isinstance(link, FaultyLink) else link
    return int(board.seed)


def _integer(options: dict[str, str], key: str, default: int | None) -> int | None:
    if key not in options:
        return default
    text = options[key].strip()
    try:
        value = ascii_int(text)
    except ValueError:
        raise ConfigError(f"emulator option {key}={text!r}: expected an integer") from None
    if value < 0:
        raise ConfigError(f"emulator option {key}={value}: must be >= 0")
    return value


def _positive(options: dict[str, str], key: str, default: float) -> float:
    if key not in options:
        return default
    text = options[key].strip()
    try:
        value = ascii_float(text)
    except ValueError:
        raise ConfigError(f"emulator option {key}={text!r}: expected a number") from None
    if not 0.0 < value <= 1.0e6:
        raise ConfigError(f"emulator option {key}={text!r}: must be > 0 and <= 1e6")
    return value


def _choice(options: dict[str, str], key: str, allowed: tuple[str, ...], default: str) -> str:
    value = options.get(key, default).strip().lower()
    if value not in allowed:
        raise ConfigError(
            f"emulator option {key}={options[key]!r}: expected one of {', '.join(allowed)}"
        )
    return value


def _firmware(text: str) -> tuple[int, int, int]:
    parts = text.strip().split(".")
    try:
        numbers = tuple(ascii_int(p) for p in parts)
    except ValueError:
        numbers = ()
    if len(numbers) != 3 or not all(0 <= n <= 255 for n in numbers):
        raise ConfigError(
            f"emulator option firmware={text!r}: expected MAJOR.MINOR.PATCH, each 0..255"
        )
    return numbers  # type: ignore[return-value]
