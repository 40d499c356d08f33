"""`python -m facerig_usd.schema generate [--check]`: regenerate the FaceRig schema's generated files."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from facerig_usd.schema.generate import SCHEMA_DIR, stale_files, write_generated


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m facerig_usd.schema",
        description="Generate generatedSchema.usda and plugInfo.json from schemas/schema.usda.")
    sub = parser.add_subparsers(dest="command", required=True)
    gen = sub.add_parser("generate", help="write the generated files beside schema.usda")
    gen.add_argument("--check", action="store_true", help="write nothing; exit 1 if the generated files are stale")
    gen.add_argument("--schema-dir", type=Path, default=SCHEMA_DIR, help="folder holding schema.usda")
    args = parser.parse_args(argv)
    try:
        if args.check:
            stale = stale_files(args.schema_dir)
            for path in stale:
                print(f"stale: {path} (run `python -m facerig_usd.schema generate`)", file=sys.stderr)
            return 1 if stale else 0
        for path in write_generated(args.schema_dir):
            print(f"wrote {path}")
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
