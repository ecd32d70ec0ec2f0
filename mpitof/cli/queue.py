"""``mpitof queue``: list the capture daemon's sweep plans, cancel one, pause or resume."""

from __future__ import annotations

import argparse
import json
from typing import Any

from mpitof.cli.status import add_client_flags, connect

EPILOG = """\
examples:
  mpitof queue                       # the most recent plans and their progress
  mpitof queue --cancel 7            # stop plan 7 (its file is kept, marked aborted)
  mpitof queue --pause               # start no new sweep; the running one finishes
  mpitof queue --resume              # start again (also after a full disk paused it)

exit codes: 0 done, 2 bad flags or config, 3 no daemon answers, 6 the daemon refused
(e.g. no such sweep: its error code is in the message), 7 the [daemon] extra is not
installed.
"""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "queue",
        help="list, cancel, pause or resume the capture daemon's sweeps",
        description="List the capture daemon's sweep plans with their progress; cancel one; "
        "pause or resume the queue.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_client_flags(p)
    action = p.add_mutually_exclusive_group()
    action.add_argument("--cancel", metavar="ID", type=int, help="cancel sweep plan ID")
    action.add_argument("--pause", action="store_true", help="start no new sweep until --resume")
    action.add_argument("--resume", action="store_true", help="start sweeps again")
    p.add_argument("-n", "--limit", type=int, default=20, metavar="N", help="list the N most recent plans (default 20)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from mpitof.errors import ConfigError

    if not 0 <= args.limit <= 10_000:
        raise ConfigError(f"--limit: {args.limit} is outside 0..10000")
    with connect(args) as client:
        if args.cancel is not None:
            answer: Any = client.cancel(args.cancel)
            lines = [f"sweep {answer['id']}: {answer['state']}" + _stop_note(answer)]
        elif args.pause or args.resume:
            answer = client.pause() if args.pause else client.resume()
            lines = [
                "queue paused" if answer["paused"] else "queue running",
                f"{answer['depth']} waiting" + (f", capturing sweep {answer['current']}" if answer["current"] else ""),
            ]
        else:
            answer = client.sweeps(limit=args.limit)
            lines = format_sweeps(answer["sweeps"])
    if args.json:
        print(json.dumps(answer, indent=2))
    else:
        for line in lines:
            print(line)
    return 0


def _stop_note(job: dict[str, Any]) -> str:
    if job["state"] == "capturing":
        return " (stops after the frame in flight; the file is kept, marked aborted)"
    return ""


def format_sweeps(sweeps: list[dict[str, Any]]) -> list[str]:
    """A table of sweep plans, one line per plan (its latest sweep)."""
    if not sweeps:
        return ["no sweep plans"]
    rows = [("ID", "STATE", "FRAMES", "SWEEPS", "SOLVE", "FILE", "LABEL")]
    for job in sweeps:
        run = job["runs"][-1] if job["runs"] else None
        repeat = job["plan"]["repeat"]
        rows.append(
            (
                str(job["id"]),
                job["state"],
                f"{run['frames_done']}/{run['frames_total']}" if run else f"0/{len(job['plan']['frequency_index'])}",
                f"{job['runs_done']}/{repeat if repeat is not None else 'inf'}",
                run["solve"]["state"] if run else ("planned" if job["plan"]["solve"] else "off"),
                run["relative_path"] if run else (job["plan"]["output"] or "(auto)"),
                job["label"] or "",
            )
        )
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return ["  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=False)).rstrip() for row in rows]
