"""The ``guider`` command line: the entry point of the console script (the sub-commands are in
:mod:`sb3_guider.commands`; nothing imports this module)."""

from __future__ import annotations

import sys

from guider_envs import ScenarioError
from sb3_guider.commands.parser import build_parser

__all__ = ["build_parser", "main"]


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``guider`` console script."""
    parser = build_parser()
    if not (sys.argv[1:] if argv is None else argv):
        parser.print_help(sys.stderr)  # the command list, rather than "the following arguments are required"
        return 2
    args = parser.parse_args(argv)
    args.argv = ["guider", *(sys.argv[1:] if argv is None else argv)]  # what ran, for reports
    try:
        return int(args.func(args))
    except (ValueError, ScenarioError) as error:
        print(f"guider {args.command}: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
