"""``wmr-logs`` subcommands, one module each (as cantools' ``subparsers``).

Each module exposes ``add_subparser(subparsers)`` and binds its ``_do_<name>(args)`` with
``set_defaults(func=…)``. A module that fails to import (a missing optional dependency)
becomes a stub that says why, so the other subcommands keep working.
"""

#: subcommand modules, in the order ``wmr-logs --help`` lists them
COMMANDS = ("summary", "report", "compare", "export", "recover")
