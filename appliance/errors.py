"""Exceptions with messages meant for the user (the CLI prints them and exits non-zero)."""


class ApplianceError(Exception):
    """Base class: a clear, user-facing error."""


class DataFormatError(ApplianceError):
    """A file or message is truncated, corrupt or of the wrong layout.

    The message always names the file (or message key) and what was wrong.
    """


class ConfigError(ApplianceError):
    """A configuration file or value is invalid."""
