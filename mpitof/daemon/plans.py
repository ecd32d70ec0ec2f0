"""Turning a submitted :class:`~mpitof.daemon.models.SweepRequest` into a checked
:class:`~mpitof.daemon.jobs.Plan`: defaults from the configuration, limits from the
board, output paths inside the data root.

Every refusal is a :class:`~mpitof.errors.DaemonError` whose ``status_code`` and
``code`` the API answers with.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from mpitof.config import Config, parse_frequencies
from mpitof.constants import MAX_FREQUENCY_INDEX, MAX_INTEGRATION_TIME_US, MIN_INTEGRATION_TIME_US
from mpitof.daemon.jobs import Plan, Run
from mpitof.daemon.models import AdaptivePlan, SweepRequest
from mpitof.daemon.security import resolve_output_path
from mpitof.errors import CalibrationError, ConfigError, DaemonError, StorageError


def refuse(status: int, code: str, message: str) -> DaemonError:
    """The error for a refused request (``status_code`` and ``code`` set)."""
    return DaemonError(message, status_code=status, code=code)


def file_status(path: Path) -> tuple[str, int, int] | None:
    """``(status, frames captured, frames planned)`` of a sweep file, or None if it is
    not a readable mpitof sweep."""
    from mpitof.capture.layout import open_sweep_file

    try:
        with open_sweep_file(path) as h5:
            status = h5["entry"].attrs.get("status", "")
            status = status.decode() if isinstance(status, bytes) else str(status)
            captured = h5["entry/sweep/captured"][...]
            return status, int(captured.sum()), int(captured.size)
    except (StorageError, OSError, KeyError):
        return None


def file_is_adaptive(path: Path) -> bool:
    """Whether ``path`` is an adaptive sweep file (False if it cannot be read)."""
    from mpitof.capture.layout import open_sweep_file

    try:
        with open_sweep_file(path) as h5:
            return "adaptive" in h5["entry"]
    except (StorageError, OSError, KeyError):
        return False


def explicit_output(data_root: Path, plan: Plan, reserved: tuple[Path, ...] = ()) -> Path | None:
    """The file a plan names (None for auto-numbered files)."""
    if plan.output is None or plan.output.endswith("/"):
        return None
    return resolve_output_path(data_root, plan.output, reserved=reserved)


def next_run_path(data_root: Path, plan: Plan, template: str, reserved: tuple[Path, ...] = ()) -> Path:
    """Where the next sweep of ``plan`` goes, checked inside the data root again
    (``template``: ``[output] filename_template`` for auto-numbered files).

    Raises
    ------
    DaemonError
        403 if the path is refused now, 409 (``exists``) if its file exists.
    StorageError
        If its directory cannot be made.
    """
    from mpitof.capture.output import next_sweep_path, prepare_directory

    output = plan.output
    if output is None:
        return next_sweep_path(data_root, template)
    if output.endswith("/"):
        directory = resolve_output_path(data_root, output, directory=True, reserved=reserved)
        return next_sweep_path(directory, template)
    path = resolve_output_path(data_root, output, reserved=reserved)
    prepare_directory(path.parent)
    if os.path.lexists(path):
        raise refuse(409, "exists", f"{output} already exists in the data root; sweeps are never overwritten")
    return path


def file_config(config: Config, plan: Plan) -> dict[str, Any]:
    """The configuration a sweep file of ``plan`` records (the plan's sweep and solver)."""
    data = config.model_dump(mode="json")
    data["sweep"] = {
        "frequencies": plan.frequencies,
        "integration_time_us": plan.integration_time_us,
        "auto_exposure": plan.auto_exposure,
    }
    data["solver"].update(enabled=plan.solve, max_components=plan.max_components, method=plan.method)
    return data


def resolve_plan(
    request: SweepRequest,
    *,
    config: Config,
    data_root: Path,
    device: dict[str, Any],
    calibration: Any = None,
    claimed: dict[Path, int] | None = None,
    reserved: tuple[Path, ...] = (),
) -> tuple[Plan, Run | None]:
    """Fill in the defaults and check a request.

    Parameters
    ----------
    request : SweepRequest
        The validated body.
    config : Config
        Defaults for the unset fields.
    data_root : Path
        Outputs must resolve inside it.
    device : dict
        The board's limits (``max_frequency_index``, ``min_integration_time_us``,
        ``max_integration_time_us``, ``serial_number``); empty before the device was
        ever opened (the nominal limits apply, the board checks again at capture).
    calibration : Calibration, optional
        Checked against the plan's frequencies and the board's serial number.
    claimed : dict, optional
        Files already claimed by queued plans (path -> plan id).
    reserved : tuple of Path
        Directories no output may lie in (the state directory).

    Returns
    -------
    (Plan, Run or None)
        For a resume request, the run that finishes the file.

    Raises
    ------
    DaemonError
        400 ``invalid_plan``, 403 ``path_refused``, 409 ``exists`` or ``conflict``.
    """
    solver = config.solver
    solve = solver.enabled if request.solve is None else request.solve
    k = request.max_components or solver.max_components
    method = request.method or solver.method
    if request.resume is not None:
        return _resolve_resume(
            request, data_root=data_root, solve=solve, k=k, method=method, claimed=claimed or {}, reserved=reserved
        )
    top = int(device.get("max_frequency_index") or MAX_FREQUENCY_INDEX)
    spec = request.frequencies if request.frequencies is not None else config.sweep.frequencies
    try:
        indices = parse_frequencies(spec, max_index=top)
    except ConfigError as exc:
        raise refuse(400, "invalid_plan", str(exc)) from None
    except (OverflowError, MemoryError, ValueError) as exc:  # a number too large to expand
        raise refuse(
            400, "invalid_plan",
            f"frequencies: {spec[:40]!r}{'...' if len(spec) > 40 else ''} is too large to expand "
            f"({type(exc).__name__}); the board's indices are 1..{top}",
        ) from None
    t_us = request.integration_time_us or config.sweep.integration_time_us
    auto = request.auto_exposure if request.auto_exposure is not None else (
        config.sweep.auto_exposure and request.integration_time_us is None
    )
    lo = float(device.get("min_integration_time_us") or MIN_INTEGRATION_TIME_US)
    hi = float(device.get("max_integration_time_us") or MAX_INTEGRATION_TIME_US)
    if not lo <= t_us <= hi:
        raise refuse(400, "invalid_plan", f"integration time {t_us:g} us is outside the board's range {lo:g}..{hi:g} us")
    adaptive = _resolve_adaptive(request, config, k, len(indices))
    roi = _resolve_roi(request.roi if request.roi is not None else config.sweep.roi, device)
    _check_components(solve, k, len(indices))
    if solve and calibration is not None and device.get("serial_number"):
        from mpitof.calibration import check_plan

        try:
            check_plan(calibration, serial_number=device["serial_number"], frequency_index=indices)
        except CalibrationError as exc:
            raise refuse(400, "invalid_plan", str(exc)) from None
    plan = Plan(
        frequencies=spec,
        frequency_index=indices,
        integration_time_us=float(t_us),
        repeat=None if request.continuous else request.repeat,
        interval_s=float(request.interval_s),
        solve=bool(solve),
        max_components=int(k),
        method=str(method),
        output=request.output,
        adaptive=adaptive,
        auto_exposure=bool(auto),
        roi=roi,
    )
    if request.output is not None:
        directory = request.output.endswith("/")
        path = resolve_output_path(data_root, request.output, directory=directory, reserved=reserved)
        if not directory:
            if os.path.lexists(path):
                raise refuse(409, "exists", f"{request.output} already exists in the data root; sweeps are never overwritten")
            if claimed and path in claimed:
                raise refuse(409, "exists", f"{request.output} is already claimed by queued plan {claimed[path]}")
    return plan, None


def _resolve_adaptive(request: SweepRequest, config: Config, k: int, n_candidates: int) -> AdaptivePlan | None:
    """An adaptive request's settings, with ``[adaptive]``'s defaults; None for a plain plan."""
    if request.adaptive is None:
        return None
    from mpitof.capture.adaptive import AdaptiveSettings

    defaults = getattr(config, "adaptive", None)
    ask = request.adaptive
    target = ask.target_depth_std_m or getattr(defaults, "target_depth_std_m", None)
    plan = AdaptivePlan(
        target_depth_std_m=float(target or AdaptiveSettings().target_depth_std_m),
        max_frames=ask.max_frames if ask.max_frames is not None else getattr(defaults, "max_frames", None),
        max_time_s=ask.max_time_s if ask.max_time_s is not None else getattr(defaults, "max_time_s", None),
    )
    if n_candidates < 2 * k + 1:
        raise refuse(
            400, "invalid_plan",
            f"an adaptive plan for {k} paths needs at least {2 * k + 1} candidate frequencies, it has {n_candidates}",
        )
    if plan.max_frames is not None and plan.max_frames < 2 * k + 1:
        raise refuse(
            400, "invalid_plan",
            f"max_frames {plan.max_frames} is below the {2 * k + 1} frames {k} paths need (2K+1); "
            "raise max_frames or lower max_components",
        )
    return plan


def _resolve_roi(text: str | None, device: dict[str, Any]) -> list[int] | None:
    """A request's window as ``[x0, x1, y0, y1]``, checked against the sensor when its size is known."""
    if text is None:
        return None
    from mpitof.config.parsing import parse_roi

    try:
        x0, x1, y0, y1 = parse_roi(text)
    except ConfigError as exc:
        raise refuse(400, "invalid_plan", str(exc)) from None
    width, height = device.get("width"), device.get("height")
    if width and height and not (x1 <= int(width) and y1 <= int(height)):
        raise refuse(
            400, "invalid_plan",
            f"roi {text} is outside the {int(width)}x{int(height)} sensor; x1 <= {int(width)}, y1 <= {int(height)}",
        )
    return [x0, x1, y0, y1]


def adaptive_settings(plan: Plan) -> Any:
    """The :class:`~mpitof.capture.adaptive.AdaptiveSettings` of an adaptive plan."""
    from mpitof.capture.adaptive import AdaptiveSettings

    assert plan.adaptive is not None
    return AdaptiveSettings(
        target_depth_std_m=plan.adaptive.target_depth_std_m,
        max_frames=plan.adaptive.max_frames,
        max_time_s=plan.adaptive.max_time_s,
        max_components=plan.max_components,
        candidates=tuple(plan.frequency_index),
        integration_time_us=None if plan.auto_exposure else plan.integration_time_us,
        auto_exposure=plan.auto_exposure,
    )


def _check_components(solve: bool, k: int, n_freq: int) -> None:
    if solve and n_freq < 2 * k + 1:
        raise refuse(
            400,
            "invalid_plan",
            f"{k} components need at least {2 * k + 1} frequencies (2K+1), the plan has {n_freq}; "
            "lower max_components or set solve=false",
        )


def _resolve_resume(
    request: SweepRequest,
    *,
    data_root: Path,
    solve: bool,
    k: int,
    method: str,
    claimed: dict[Path, int],
    reserved: tuple[Path, ...],
) -> tuple[Plan, Run]:
    assert request.resume is not None
    path = resolve_output_path(data_root, request.resume, reserved=reserved)
    if path in claimed:  # checked before opening it: its writer may hold it
        raise refuse(409, "conflict", f"{request.resume} belongs to plan {claimed[path]}, which will finish it")
    found = file_status(path)
    if found is None:
        raise refuse(400, "invalid_plan", f"{request.resume} is not an mpitof sweep file in the data root")
    status, captured, planned = found
    if status == "complete":
        raise refuse(409, "conflict", f"{request.resume} is already complete; nothing to resume")
    from mpitof.capture.layout import open_sweep_file

    with open_sweep_file(path) as h5:
        indices = [int(n) for n in h5["entry/sweep/frequency_index"][...]]
        t_us = float(h5["entry"].attrs["planned_integration_time_us"])
    _check_components(solve, k, len(indices))
    plan = Plan(
        frequencies=",".join(str(n) for n in indices),
        frequency_index=indices,
        integration_time_us=t_us,
        repeat=1,
        interval_s=0.0,
        solve=bool(solve),
        max_components=int(k),
        method=str(method),
        output=None,
        resume=request.resume,
    )
    return plan, Run(number=1, path=path, frames_total=planned, frames_done=captured, needs_resume=True)
