"""Reading ncic MCAP recordings: info, check, recover, plot, export, stats (``ncic log …``)."""

from .check import CheckReport, check, format_check
from .export import ExportError, export
from .info import format_info, info
from .plot import plot
from .reader import LogError, LogScan, scan
from .recover import RecoverReport, recover
from .stats import format_stats, stats

__all__ = [
    "CheckReport", "ExportError", "LogError", "LogScan", "RecoverReport", "check", "export", "format_check",
    "format_info", "format_stats", "info", "plot", "recover", "scan", "stats",
]
