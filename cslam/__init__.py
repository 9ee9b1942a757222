"""consensus-slam: the user-facing side (CLI, drivers, recorder, metrics, report)."""

__version__ = "0.1.0"
