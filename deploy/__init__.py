"""Fleet launcher: supervisord configuration from a scenario and the ``cpf run/up/status/down``
commands (see ``deploy/cli.py`` for the module layout)."""
