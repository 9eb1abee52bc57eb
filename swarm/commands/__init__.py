"""One module per ``swarm`` sub-command.

Each module defines ``NAME``, ``HELP``, ``add_arguments(parser)`` and ``run(args) -> int``.
Modules are imported only when their command runs, so ``swarm --help`` stays fast and a
command that needs torch does not make the others pay for it.
"""


PIPED_WIDTH = 250
"""Columns of a table written to a pipe or a file (with no ``COLUMNS`` set)."""


def console(**kw):
    """The rich console the commands print tables with: names and paths as they are (rich
    would read ``:x:`` in ``policy:x:shield`` as an emoji and ``[..]`` as markup).

    Piped, with no ``COLUMNS`` set, rich would fit a table into 80 columns, cutting numbers
    and names to a few characters (``office-4…``); there it is as wide as it needs instead.
    On a terminal, names fold onto more lines where a column is too narrow."""
    import os
    import sys

    from rich.console import Console

    out = kw.get("file", sys.stderr if kw.get("stderr") else sys.stdout)
    if kw.get("width") is None and "COLUMNS" not in os.environ and not (hasattr(out, "isatty") and out.isatty()):
        kw["width"] = PIPED_WIDTH
    return Console(emoji=False, markup=False, **kw)
