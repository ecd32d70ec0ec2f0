"""A soft motor for a parameter of the emulated scene (``configs/scenes/*.toml``
``[parameters]``, e.g. ``sheet_distance_m``): moving it changes the scene of the
running emulator, so the next sweep sees the new value."""

from __future__ import annotations

import asyncio
from typing import Any

from bluesky.protocols import Location
from ophyd_async.core import AsyncStatus, StandardReadable, soft_signal_r_and_setter
from ophyd_async.core import StandardReadableFormat as Format


class SceneMotor(StandardReadable):
    """One parameter of an in-process emulator's scene, as a Bluesky movable.

    ``bps.mv(sheet, 0.8)`` sets it on the board (:meth:`mpitof.emulator.board.Board.set_scene_parameter`),
    ``readback`` reads it back from the scene the sensor now renders, and
    ``setpoint`` holds what was asked.

    Parameters
    ----------
    board : Board, or a back end with a ``board`` attribute
        The emulated board (``DirectBackend("emulator://small-sheet?...", ...)``, or
        its ``board``).
    parameter : str
        A name of the scene's ``[parameters]`` table, or a dotted path such as
        ``layers.0.depth_m``.
    units : str
        The parameter's units (metres for the distances).
    name : str
        The device name (default: the parameter).

    Raises
    ------
    ConfigError
        If the back end is not an in-process emulator, or the scene has no such
        parameter (one line each).
    """

    def __init__(self, board: Any, parameter: str, *, units: str = "m", name: str = ""):
        self._board = getattr(board, "board", board)
        self.parameter = parameter
        start = float(self._board.scene_parameter(parameter))
        with self.add_children_as_readables(Format.HINTED_SIGNAL):
            self.readback, self._set_readback = soft_signal_r_and_setter(float, start, units=units)
        with self.add_children_as_readables(Format.CONFIG_SIGNAL):
            self.setpoint, self._set_setpoint = soft_signal_r_and_setter(float, start, units=units)
        super().__init__(name=name or parameter)

    def set_name(self, name: str, *, child_name_separator: str | None = None) -> None:
        """Name the device; the read-back is the device's own name in events (``sheet_distance_m``)."""
        super().set_name(name, child_name_separator=child_name_separator)
        self.readback.set_name(name)

    @AsyncStatus.wrap
    async def set(self, value: float) -> None:
        """Move the scene parameter to ``value`` (at once: the emulator has no inertia)."""
        self._set_setpoint(float(value))
        now = await asyncio.to_thread(self._board.set_scene_parameter, self.parameter, float(value))
        self._set_readback(float(now))

    async def locate(self) -> Location[float]:
        """Where the parameter was asked to be and where the scene has it."""
        return {"setpoint": await self.setpoint.get_value(), "readback": await self.readback.get_value()}
