"""One module per ``swarm`` sub-command.

Each module defines ``NAME``, ``HELP``, ``add_arguments(parser)`` and ``run(args) -> int``.
Modules are imported only when their command runs, so ``swarm --help`` stays fast and a
command that needs torch does not make the others pay for it.
"""


def console(**kw):
    """The rich console the commands print tables with: names and paths as they are (rich
    would read ``:x:`` in ``policy:x:shield`` as an emoji and ``[..]`` as markup)."""
    from rich.console import Console

    return Console(emoji=False, markup=False, **kw)
