"""``swarmd log summary | plot | export``: offline analysis of the daemons' MCAP files."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

__all__ = ["add_parser"]


def _align(args: argparse.Namespace) -> bool | None:
    return {"auto": None, "yes": True, "no": False}[args.align]


def _cmd_summary(args: argparse.Namespace) -> int:
    from swarmd.analysis.connectivity import DEFAULT_WINDOWS_S
    from swarmd.analysis.summary import format_text, load_digests, summarise

    digests = load_digests(args.files, jobs=args.jobs)
    report = summarise(digests, align=_align(args),
                       windows_s=tuple(args.window) if args.window else DEFAULT_WINDOWS_S)
    if args.json:
        json.dump(report, sys.stdout, indent=2, default=_jsonable)
        sys.stdout.write("\n")
    else:
        print(format_text(report))
    for msg in report["warnings"]:
        print(f"swarmd log: warning: {msg}", file=sys.stderr)
    return 0


def _jsonable(x: Any) -> Any:
    raise TypeError(f"{type(x).__name__} is not JSON serialisable")


def _cmd_plot(args: argparse.Namespace) -> int:
    from swarmd.analysis.plots import plot_files

    written = plot_files(args.files, args.out, align=_align(args), jobs=args.jobs)
    for p in written:
        print(p)
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from swarmd.analysis.export import export_csv

    written = export_csv(args.files, args.csv, align=_align(args))
    print(f"{len(written)} CSV files and COLUMNS.md in {args.csv}")
    return 0


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("log", help="analyse MCAP recordings (summary, plots, CSV)",
                       description="Offline analysis of the MCAP files the daemons wrote, one "
                       "per drone, possibly from machines with different clocks.")
    lsub = p.add_subparsers(dest="log_command", required=True, metavar="ACTION")

    def common(q: argparse.ArgumentParser) -> None:
        q.add_argument("files", nargs="+", metavar="FILE", help="MCAP files, one per drone")
        q.add_argument("--align", choices=("auto", "yes", "no"), default="auto",
                       help="shift clocks by the offsets estimated from message ages (auto: "
                       "when an offset exceeds its uncertainty)")

    s = lsub.add_parser("summary", help="what happened: arrivals, coordination error, links, "
                        "ticks, connectivity", description="Read each file once and print "
                        "the summary; --json for the full report.")
    common(s)
    s.add_argument("--json", action="store_true", help="print the report as JSON")
    s.add_argument("--window", type=float, action="append", metavar="T",
                   help="connectivity window T in s (repeatable; default 0.25 .. 10 s)")
    s.add_argument("--jobs", type=int, help="files read in parallel (default: the cores)")
    s.set_defaults(func=_cmd_summary)

    g = lsub.add_parser("plot", help="PNG figures in the style of the thesis's chapter 4",
                        description="Write PNG figures (needs matplotlib: pip install "
                        "'swarmd[plot]').")
    common(g)
    g.add_argument("-o", "--out", required=True, help="output folder")
    g.add_argument("--jobs", type=int, help="files read in parallel (default: the cores)")
    g.set_defaults(func=_cmd_plot)

    e = lsub.add_parser("export", help="one CSV per channel and drone",
                        description="Write DIR/<drone>/<channel>.csv and DIR/COLUMNS.md, which "
                        "describes every column from the schemas stored in the files.")
    common(e)
    e.add_argument("--csv", required=True, metavar="DIR", help="output folder")
    e.set_defaults(func=_cmd_export)


