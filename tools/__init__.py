"""The ``more`` command-line program: one thin subcommand per stage."""
