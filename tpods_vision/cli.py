"""The ``tpods`` command. Each subcommand lives in ``tpods_vision/commands/<name>.py``
and provides ``add_arguments(parser)`` and ``run(args) -> int``. Modules are
imported only when their subcommand runs, so one broken stage cannot break the rest.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from tpods_vision.config import ConfigError

COMMANDS = {
    "analyze": "controllability, eigenvalues and PWM thrust modulation of a configuration",
    "control": "closed-loop controller comparison (DLQR, SDR, PI-NZSP-SDR, tracker)",
    "trajectory": "fuel/energy-optimal trajectories (TPBVP and direct method)",
    "render": "render every camera of a scene to PNG with ground truth",
    "estimate": "Monte Carlo consistency of the relative-navigation EKF",
    "run": "one closed-loop vision-in-the-loop scenario run",
    "eval": "the default evaluation suite (or a dataset's pose accuracy)",
    "dataset": "generate, verify and inspect synthetic datasets",
    "calibrate": "camera intrinsics and rig extrinsics calibration",
}


def _load(name: str):
    return importlib.import_module(f"tpods_vision.commands.{name}")


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="tpods", description="TPODS vision-based relative "
                                     "navigation toolkit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, help_text in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if only is None or only == name:
            _load(name).add_arguments(p)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    name = next((a for a in argv if not a.startswith("-")), None)
    if name not in COMMANDS:
        build_parser(only="__none__").print_help()
        return 0 if not argv or argv[0] in ("-h", "--help") else 2
    parser = build_parser(only=name)
    args = parser.parse_args(argv)
    try:
        return int(_load(name).run(args) or 0)
    except ConfigError as e:
        print(f"tpods {name}: config error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"tpods {name}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
