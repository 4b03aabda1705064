"""``swarmd run | demo | ctl | sim | traj | log``: the command line.

Only this module maps errors to exit codes and configures logging. Each command group lives in
its own module with ``add_parser(subparsers)``; the parser stores the handler as ``func``, which
returns the process exit status.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from swarmd import __version__
from swarmd.errors import SwarmdError

# command group -> module with add_parser(); imported lazily so `swarmd --help` stays fast
_GROUPS = (
    "swarmd.traj_cli",
    "swarmd.sim.cli",
    "swarmd.daemon_cli",
    "swarmd.sim.autopilot_cli",
    "swarmd.analysis.cli",
    "swarmd.service_cli",
)

EXIT_ERROR = 2


def configure_logging(level: str = "info") -> None:
    """structlog, once: a console renderer on a TTY, JSON lines otherwise (journald, Docker).

    Log events also go to every sink in :data:`swarmd.logsink.SINKS` (the daemon's recorder).
    """
    import logging

    import structlog

    from swarmd.logsink import forward_to_sinks

    lvl = logging.getLevelNamesMapping().get(level.upper())
    if lvl is None:
        raise SwarmdError(f"unknown log level {level!r} (debug, info, warning, error)")
    renderer: structlog.typing.Processor
    if sys.stderr.isatty():
        renderer = structlog.dev.ConsoleRenderer()
    else:
        renderer = structlog.processors.JSONRenderer()
    structlog.configure(
        processors=[
            structlog.contextvars.merge_contextvars,
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso", utc=True),
            forward_to_sinks,
            renderer,
        ],
        wrapper_class=structlog.make_filtering_bound_logger(lvl),
        logger_factory=structlog.PrintLoggerFactory(sys.stderr),
        cache_logger_on_first_use=False,
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="swarmd",
        description="Closed-loop time coordination for multirotor swarms.",
    )
    parser.add_argument("--version", action="version", version=f"swarmd {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in _GROUPS:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name != name:
                raise
            continue
        mod.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    func = getattr(args, "func", None)
    if func is None:
        parser.print_help()
        return EXIT_ERROR
    try:
        return int(func(args))
    except SwarmdError as exc:
        print(f"swarmd: error: {exc}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        return 0


if __name__ == "__main__":
    raise SystemExit(main())
