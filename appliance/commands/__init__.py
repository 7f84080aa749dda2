"""Subcommands of the ``appliance`` console script, one module per command (see appliance.cli)."""
