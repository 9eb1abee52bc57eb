"""One module per ``swarm`` sub-command.

Each module defines ``NAME``, ``HELP``, ``add_arguments(parser)`` and ``run(args) -> int``.
Modules are imported only when their command runs, so ``swarm --help`` stays fast and a
command that needs torch does not make the others pay for it.
"""
