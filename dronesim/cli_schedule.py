"""`dronesim schedule check FILE|NAME`: print the feasibility verdict; exit 1 if infeasible.
`dronesim schedule show FILE|NAME`: print the schedule as JSON."""

import argparse
import json
from pathlib import Path

from dronesim.cli import CLIError
from dronesim.validate import check_schedule


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", metavar="ACTION")
    c = sub.add_parser("check", help="analytic + simulated feasibility verdict")
    c.add_argument(
        "schedule", help="built-in name (none, sines, shift:J, nshift:J) or schedule file"
    )
    c.add_argument("--duration", type=float, default=None, help="seconds to check [s]")
    c.add_argument("--no-sim", action="store_true", help="analytic bounds only")
    c.add_argument("--json", action="store_true", help="print the full result as JSON")
    s = sub.add_parser("show", help="print the schedule as JSON")
    s.add_argument(
        "schedule", help="built-in name (none, sines, shift:J, nshift:J) or schedule file"
    )
    s.add_argument("--save", default=None, help="also write it to this JSON file")


def run(args: argparse.Namespace) -> int:
    from dronesim.feasibility import check
    from dronesim.schedule import load_schedule

    if args.action is None:
        raise CLIError("schedule needs an action: check or show")
    if Path(args.schedule).is_dir():
        raise CLIError(f"schedule {args.schedule} is a directory, not a schedule file")
    sch = load_schedule(args.schedule)
    check_schedule(
        sch, f"schedule {args.schedule}", args.duration if args.action == "check" else None
    )
    if args.action == "show":
        print(json.dumps(sch.to_dict()))
        if args.save:
            sch.save(args.save)
        return 0
    if args.duration is not None and not (args.duration > 0 and args.duration < 1e5):
        raise CLIError(f"--duration must be positive, got {args.duration}")
    res = check(sch, duration=args.duration, simulate=not args.no_sim)
    if args.json:
        print(json.dumps(res, indent=1))
    else:
        print(f"analytic: {res['analytic']['verdict']}")
        if res["simulated"] is not None:
            print(f"simulated: {res['simulated']['verdict']}")
        print("FEASIBLE" if res["feasible"] else "INFEASIBLE")
    return 0 if res["feasible"] else 1
