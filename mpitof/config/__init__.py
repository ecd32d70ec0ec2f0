"""Configuration: pydantic models, TOML files, environment variables and flags.

Precedence, highest first:

1. command-line flags;
2. environment variables (``MPITOF_DEVICE``, ``MPITOF_FREQUENCIES``,
   ``MPITOF_INTEGRATION_TIME``, ``MPITOF_OUTPUT_DIR``, ``MPITOF_CALIBRATION``);
3. the config file: ``--config FILE``, else ``$MPITOF_CONFIG``, else the first that
   exists of ``./mpitof.toml``, ``$XDG_CONFIG_HOME/mpitof/config.toml`` (default
   ``~/.config/mpitof/config.toml``) and ``/etc/mpitof/config.toml``;
4. the defaults, which are the models' defaults below (``configs/default.toml``
   spells them out).

A bad value anywhere raises :class:`~mpitof.errors.ConfigError` with one line that
names the file (or variable, or flag), the field and what is wrong.

The package is split by job: :mod:`~mpitof.config.models` (the pydantic models),
:mod:`~mpitof.config.parsing` (frequency plans, durations and numbers from text) and
:mod:`~mpitof.config.loading` (files, environment and flags); every public name is
importable from ``mpitof.config``.
"""

from __future__ import annotations

from mpitof.config.loading import ENV_PREFIX, config_search_path, find_config_file, load_config
from mpitof.config.models import (
    DEFAULT_DEVICE_URL,
    MAX_TEMPLATE_WIDTH,
    AdaptiveConfig,
    Config,
    DaemonConfig,
    DeviceConfig,
    OutputConfig,
    SolverConfig,
    SweepConfig,
    check_filename_template,
)
from mpitof.config.parsing import (
    MAX_INDEX_DIGITS,
    MAX_PROTOCOL_INDEX,
    MAX_SPEC_CHARS,
    ascii_float,
    ascii_int,
    frequency_spec_text,
    parse_duration_us,
    parse_frequencies,
    parse_integration_time,
    parse_length_m,
    parse_roi,
    parse_time_s,
)

__all__ = [
    "DEFAULT_DEVICE_URL",
    "ENV_PREFIX",
    "MAX_INDEX_DIGITS",
    "MAX_PROTOCOL_INDEX",
    "MAX_SPEC_CHARS",
    "MAX_TEMPLATE_WIDTH",
    "AdaptiveConfig",
    "Config",
    "DaemonConfig",
    "DeviceConfig",
    "OutputConfig",
    "SolverConfig",
    "SweepConfig",
    "ascii_float",
    "ascii_int",
    "check_filename_template",
    "config_search_path",
    "find_config_file",
    "frequency_spec_text",
    "load_config",
    "parse_duration_us",
    "parse_integration_time",
    "parse_frequencies",
    "parse_length_m",
    "parse_roi",
    "parse_time_s",
]
