"""``nldamp config``: check a service's config file, or write an example."""

from __future__ import annotations

import argparse

from nldamp.app.config import example, load
from nldamp.cli.common import Subparsers, add_backend_arg


def add_parser(subparsers: Subparsers[argparse.ArgumentParser], summary: str) -> argparse.ArgumentParser:
    p = subparsers.add_parser("config", help=summary,
                              description="`nldamp config check FILE`: every problem of a `nldamp run --config` "
                                          "file, each with its key, value and what is allowed (exit 2), or what it "
                                          "runs. `nldamp config example [--backend sim|zenoh|can]`: a commented "
                                          "file.")
    sub = p.add_subparsers(dest="config_command", required=True)
    check = sub.add_parser("check", help="check a config file")
    check.add_argument("file", metavar="FILE.toml")
    check.set_defaults(func=check_main)
    ex = sub.add_parser("example", help="print a commented config file")
    add_backend_arg(ex)
    ex.set_defaults(func=example_main)
    return p


def check_main(args: argparse.Namespace) -> int:
    spec = load(args.file).spec
    task = spec.task
    print(f"{args.file}: ok — robot {spec.robot.id!r} ({spec.robot.n_joints} joints), backend "
          f"{spec.backend.kind}, {spec.controller.preset} at {spec.loop.rate:g} Hz, "
          f"F_r {task.force:g} N, " + ("until stopped" if task.until_stopped else f"for {task.duration:g} s"))
    return 0


def example_main(args: argparse.Namespace) -> int:
    print(example(args.backend), end="")
    return 0
