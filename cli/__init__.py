"""The ``planner`` command line: one entry point, one sub-command per job (see ``cli.main``)."""
