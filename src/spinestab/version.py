"""The version of spinestab (read by the build from here; the facade re-exports it)."""

__version__ = "0.1.0"
