"""The ``more`` command: one thin subcommand per stage.

    more sim generate --regime rigid_np --episodes 64 --out data/rigid --seed 0
    more data info data/rigid
    more data check data/rigid
    more data show data/rigid --episode 0 --out ep0.png

Each leaf parses its own dataclass config (through :func:`more.tools.args.parse`,
which turns tyro's parse errors into one line) and calls one library function.
A :class:`~more.core.errors.MoreError` becomes one ``more: error:`` line on
stderr and exit status 2. ``more GROUP --help`` lists a group's commands and
``more --version`` prints the toolkit's version.
"""

from __future__ import annotations

import importlib
import os
import select
import sys
from collections.abc import Callable, Sequence

from more.core.errors import MoreError

# command words -> ("module:function", help); the function takes the remaining argv and
# returns an exit code. A command is one word (``more train``) or a group and a word
# (``more sim generate``).
# Modules are imported only when their command runs, so `more --help` stays fast
# and a missing optional SDK only breaks the commands that need it.
COMMANDS: dict[tuple[str, ...], tuple[str, str]] = {
    ("sim", "generate"): ("more.tools.sim_cmds:generate_cmd", "generate an episode dataset"),
    ("sim", "render-rig"): ("more.tools.sim_cmds:render_rig_cmd", "render a camera-rig capture"),
    ("sim", "standard"): ("more.tools.sim_cmds:standard_cmd", "generate the standard dataset"),
    ("sim", "library"): ("more.tools.sim_cmds:library_cmd", "build or re-check the deformables"),
    ("data", "info"): ("more.tools.data_cmds:info", "summarise a dataset"),
    ("data", "check"): ("more.tools.data_cmds:check", "validate every shard of a dataset"),
    ("data", "show"): ("more.tools.data_cmds:show", "plot one episode (PNG) or record it (.rrd)"),
    ("data", "import-runs"): ("more.tools.data_cmds:import_runs_cmd", "trial logs -> a dataset"),
    ("calib", "board"): ("more.tools.calib_cmds:board_cmd", "print a ChArUco board (PDF)"),
    ("calib", "rig"): ("more.tools.calib_cmds:rig_cmd", "calibrate a camera rig's poses"),
    ("calib", "check"): ("more.tools.calib_cmds:check_cmd", "check a rig on held-out views"),
    ("calib", "export"): ("more.tools.calib_cmds:export_cmd", "write a rig as a COLMAP model"),
    ("fuse",): ("more.tools.calib_cmds:fuse_cmd", "fuse masked RGB-D views into one cloud"),
    ("train",): ("more.tools.model_cmds:train_cmd", "train a world model or a baseline"),
    ("eval",): ("more.tools.model_cmds:eval_cmd", "compare trained runs on a split"),
    ("ship",): ("more.tools.model_cmds:ship_cmd", "a finished run as a shipped checkpoint"),
    ("paper",): ("more.tools.paper_cmds:paper_cmd", "the seed paper's tables at equal training"),
    ("run",): ("more.tools.plan_cmds:run_cmd", "run probe-then-MPC trials on a robot"),
    ("report",): ("more.tools.plan_cmds:report_cmd", "plot and tabulate MPC trials"),
    ("real", "list"): ("more.tools.real_cmds:list_cmd", "list connected RealSense cameras"),
    ("real", "record"): ("more.tools.real_cmds:record_cmd", "record cameras to a capture"),
    ("real", "segment"): ("more.tools.real_cmds:segment_cmd", "mask the object in every view"),
    ("real", "fuse"): ("more.tools.real_cmds:fuse_cmd", "fuse and track the object per frame"),
}


def _usage(group: str | None = None) -> str:
    words = [k for k in COMMANDS if group is None or k[0] == group]
    head = f"more {group} COMMAND" if group else "more [GROUP] COMMAND"
    lines = [f"usage: {head} [options]   (more [GROUP] COMMAND --help)", ""]
    for k in words:
        lines.append(f"  more {' '.join(k):<16} {COMMANDS[k][1]}")
    if group is None:
        lines += ["", "  more --version     print the toolkit's version"]
    return "\n".join(lines)


def _groups() -> set[str]:
    return {k[0] for k in COMMANDS if len(k) > 1}


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("more-wm")
    except PackageNotFoundError:  # run from a source tree that was never installed
        return "unknown (not installed)"


def _resolve(target: str) -> Callable[[list[str]], int]:
    module, func = target.split(":")
    command: Callable[[list[str]], int] = getattr(importlib.import_module(module), func)
    return command


HELP = ("-h", "--help")


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in HELP:
        print(_usage())
        return 0 if args[:1] and args[0] in HELP else 2
    if args[0] in ("-V", "--version"):
        print(f"more {_version()}")
        return 0
    if args[0] in _groups() and (len(args) == 1 or args[1] in HELP):
        # `more sim` lists the group's commands (an error without --help: no command given)
        if len(args) == 1:
            print(f"more: error: 'more {args[0]}' needs a command\n\n{_usage(args[0])}",
                  file=sys.stderr)  # fmt: skip
            return 2
        print(_usage(args[0]))
        return 0
    key = next((k for k in COMMANDS if tuple(args[: len(k)]) == k), None)
    if key is None:
        shown = " ".join(args[:2]) if len(args) > 1 and not args[1].startswith("-") else args[0]
        group = args[0] if args[0] in _groups() else None
        print(f"more: error: unknown command 'more {shown}'\n\n{_usage(group)}", file=sys.stderr)
        return 2
    func = _resolve(COMMANDS[key][0])
    try:
        return func(args[len(key) :])
    except MoreError as exc:
        print(f"more: error: {exc}", file=sys.stderr)
        return 2
    except SystemExit as exc:  # --help (tyro prints it and exits 0)
        return exc.code if isinstance(exc.code, int) else 0 if exc.code is None else 2
    except KeyboardInterrupt:
        print("more: interrupted; completed outputs are kept, rerun to resume", file=sys.stderr)
        return 130
    except BrokenPipeError:
        if not stdout_closed():
            raise  # another pipe (a worker's, a socket): a fault, not a reader leaving
        # `more data info | head`: the reader left early; silence the rest of the output
        # (Python's own flush at exit would print a traceback otherwise).
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


def stdout_closed() -> bool:
    """Whether standard output is a pipe or socket whose reader has gone: poll reports
    POLLERR on such a pipe's write end, POLLHUP on such a socket (a file, a terminal or an
    open pipe reports neither)."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, ValueError, OSError):  # replaced or closed (a test's capture)
        return False
    poller = select.poll()
    poller.register(fd, select.POLLOUT)
    # POLLERR: a pipe without a reader; POLLHUP: a socket whose peer left (a journal)
    return any(ev & (select.POLLERR | select.POLLHUP) for _, ev in poller.poll(0))


if __name__ == "__main__":
    sys.exit(main())
