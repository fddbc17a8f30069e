"""`wheelie` command line. Each subcommand lives in its own module exposing
`add_arguments(parser)` and `main(args) -> int` (exit: 0 ok, 1 criteria not met, 2 bad usage).
"""

from __future__ import annotations

import argparse
import importlib
import sys

# subcommand -> (module, help)
SUBCOMMANDS = {
    "model": ("server.model_cmd", "print a robot's figures"),
    "run": ("server.runner", "run a scenario headless and write metrics, plots, recording"),
    "serve": ("server.app", "start the app: sim loop, browser UI and HTTP API"),
    "replay": ("server.replay", "open a recording in the UI with a timeline"),
    "recover": ("server.recording_recover", "rewrite a killed recording with its summary"),
    "bridge": ("server.bridge", "run the robot bridge (controller + backend) on Zenoh"),
    "bench": ("bench.harness", "benchmark the control loop and its parts"),
    "stress": ("server.stress", "bisect a controller's push, friction or payload margin"),
    "sweep": ("server.sweep", "run a scenario over a grid or sample of parameters"),
    "tune": ("server.tune", "optimise parameters of a scenario (Optuna) into a task preset"),
    "warmup": ("server.warmup", "compile the controllers' numba kernels into the cache"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="wheelie", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        sub_parser = sub.add_parser(name, help=help_text)
        sub_parser.set_defaults(_module=module_name)
        importlib.import_module(module_name).add_arguments(sub_parser)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(importlib.import_module(args._module).main(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
