"""The ``deepracing`` command: dispatches to each role's CLI module, importing only the one asked for."""
