"""One parse step for every ``more`` leaf: a tyro config, or one ``more: error:`` line.

tyro reports a bad command line (a wrong type, an unknown or missing option) as a
boxed panel of many lines and ``SystemExit(2)``. :func:`parse` keeps what that
panel says and raises it as one :class:`~more.core.errors.MoreError` line, so a
mistake on the command line reads like any other bad input. ``--help`` is left
to tyro (it prints to stdout and exits 0).
"""

from __future__ import annotations

import contextlib
import io
import sys
from collections.abc import Sequence
from typing import TypeVar

import tyro

from more.core.errors import MoreError

T = TypeVar("T")

_BOX = str.maketrans("", "", "│╭╮╰╯┃")
_RULE_CHARS = "─━- "


def parse(config: type[T], argv: Sequence[str], prog: str) -> T:
    """``tyro.cli(config, args=argv, prog=prog)``; a parse failure raises one-line MoreError."""
    buf = io.StringIO()
    try:
        with contextlib.redirect_stderr(buf):
            cfg = tyro.cli(config, args=list(argv), prog=prog)
    except SystemExit as exc:
        if exc.code not in (0, None):
            raise MoreError(condense(buf.getvalue(), prog)) from None
        raise
    sys.stderr.write(buf.getvalue())  # anything else printed while the config was built
    return cfg


def condense(panel: str, prog: str) -> str:
    """tyro's error panel (a title, then the message, then hints between rules) as one line."""
    lines = [ln.translate(_BOX).strip() for ln in panel.splitlines()]
    lines = [ln for ln in lines if ln]
    if not lines:
        return f"{prog}: bad command line (see {prog} --help)"
    title = lines[0].strip(_RULE_CHARS)
    body: list[str] = []
    for ln in lines[1:]:
        if not ln.strip(_RULE_CHARS):
            if body:
                break  # the hints after the message's rule are left to --help
            continue
        body.append(ln)
    if title.lower().startswith("required"):
        # "Missing from PROG:" then each option with its help text: keep the options.
        options = [ln.split()[0] for ln in body if ln.startswith("-")]
        detail = f"missing {', '.join(options)}" if options else " ".join(body)
    else:
        detail = " ".join(body) or title
    return f"{prog}: {detail} (see {prog} --help)"
