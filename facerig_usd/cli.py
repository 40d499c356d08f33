"""The ``facerig`` command: one subcommand per stage tool, plus inspection.

Every subcommand prints bad input as one line (``facerig: error: <file>: <what is wrong>``) and exits 2;
``validate`` exits 1 when it finds an error.
"""
from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence

from facerig_usd import __version__
from facerig_usd.errors import FaceRigError

__all__ = ["main", "build_parser"]


def _cmd_validate(args: argparse.Namespace) -> int:
    from facerig_usd.stage import open_actor
    from facerig_usd.validators import validate_stage

    stage = open_actor(args.stage)
    findings = validate_stage(stage, only_facerig=args.facerig_only)
    errors = sum(f.severity == "error" for f in findings)
    if args.json:
        print(json.dumps({"stage": str(args.stage), "errors": errors, "findings": [f.as_dict() for f in findings]},
                         indent=2))
    else:
        for finding in findings:
            print(finding)
        warnings = len(findings) - errors
        print(f"{args.stage}: {errors} error(s), {warnings} warning(s)" if findings else f"{args.stage}: valid")
    return 1 if errors else 0


def _cmd_info(args: argparse.Namespace) -> int:
    from facerig_usd.info import summarize

    summary = summarize(args.stage)
    print(json.dumps(summary, indent=2) if args.json else summary["text"])
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="facerig",
        description="facerig-usd: turn a facial capture session into a realtime facial rig stored as USD. "
                    "An actor is a folder with a root actor.usda that composes one layer per pipeline stage.")
    parser.add_argument("--version", action="version", version=f"facerig-usd {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    validate = sub.add_parser(
        "validate", help="check an actor stage against OpenUSD's validators and the FaceRig rules",
        description="Run every registered OpenUSD validator and the FaceRig rules (faceRig:*) on a stage. Prints "
                    "each finding as SEVERITY id prim-path message. Exit status: 0 valid (warnings allowed), "
                    "1 errors found, 2 the stage could not be opened.")
    validate.add_argument("stage", help="actor folder or .usd/.usda/.usdc file")
    validate.add_argument("--json", action="store_true", help="print one JSON object for machines")
    validate.add_argument("--facerig-only", action="store_true", help="run only the FaceRig rules")
    validate.set_defaults(run=_cmd_validate)

    info = sub.add_parser("info", help="summarise an actor: scans, shapes, regions, PCA bases, takes",
                          description="Print a short human summary of an actor stage (payloads stay unloaded).")
    info.add_argument("stage", help="actor folder or .usd/.usda/.usdc file")
    info.add_argument("--json", action="store_true", help="print the summary as JSON")
    info.set_defaults(run=_cmd_info)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    run: Callable[[argparse.Namespace], int] = args.run
    try:
        return run(args)
    except FaceRigError as exc:
        print(f"facerig: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("facerig: interrupted; layers already written are complete, the one in progress was not written",
              file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
