"""MCAP telemetry for crrl_mj: a crash-tolerant writer, a CRC-checking reader, a dm_env
logging wrapper and the ``python -m crrl_mj.telemetry`` inspector.

This package imports neither mujoco nor torch: the causal package reads its tables.
"""

from .errors import (
    NonFiniteValueWarning,
    TelemetryFileError,
    TelemetryWarning,
    TelemetryWriteWarning,
    TruncatedFileWarning,
)
from .reader import (
    ChannelSummary,
    JsonDecoderFactory,
    Summary,
    episode_table,
    iter_messages,
    raw_image_to_array,
    read_metadata,
    recovery_events,
    summarize,
)
from .schemas import VEHICLES
from .wrapper import TelemetryWrapper
from .writer import McapRunWriter, git_revision

__all__ = [
    "VEHICLES",
    "ChannelSummary",
    "JsonDecoderFactory",
    "McapRunWriter",
    "NonFiniteValueWarning",
    "Summary",
    "TelemetryFileError",
    "TelemetryWarning",
    "TelemetryWrapper",
    "TelemetryWriteWarning",
    "TruncatedFileWarning",
    "episode_table",
    "git_revision",
    "iter_messages",
    "raw_image_to_array",
    "read_metadata",
    "recovery_events",
    "summarize",
]
