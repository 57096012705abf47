"""Command groups that register themselves on the CLI (see tsfreq.cli.COMMAND_MODULES)."""
