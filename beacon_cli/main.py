# Copyright 2026 The beacon_localization authors
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

"""``beacon``: the user CLI. Bad input prints one line naming the file/field and exits 2; Ctrl-C exits 130."""
from __future__ import annotations

import argparse
import importlib
import sys

from beacon_sim.errors import ConfigError

# Each subcommand module defines register(subparsers) and sets func=handler(args) -> int on its parser.
SUBCOMMANDS = ["info", "plan", "import_layout", "calibrate", "import_map", "import_readings", "evaluate", "replay",
               "play", "bag_eval", "compare", "show", "launch", "demo"]


class OneLineParser(argparse.ArgumentParser):
    """
    An argparse parser that reports a bad argument in one line and exits 2.

    The line reads ``beacon plan: error: ...``; the multi-line usage block is left out (``-h`` still prints it).
    """

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} -h)\n")


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """
    Build the ``beacon`` argument parser.

    With ``argv`` naming a subcommand, only that subcommand's module is imported (each pulls in torch, scipy,
    matplotlib or rclpy as it needs: importing them all costs seconds of start-up).
    """
    parser = OneLineParser(prog="beacon", description="Beacon placement and localization tools")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    wanted = argv[0].replace("-", "_") if argv and argv[0].replace("-", "_") in SUBCOMMANDS else None
    for name in [wanted] if wanted else SUBCOMMANDS:
        importlib.import_module(f"beacon_cli.cmd_{name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"beacon {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"beacon {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader went away (`beacon ... | head`): nothing left to say to it
        import os
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    sys.exit(main())
