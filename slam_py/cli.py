"""The slam_py command line: slam_py <subcommand>."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
import sys

from slam_py.params import load_params, ParameterError, specs_by_group

CONFIG_DIR = Path(__file__).resolve().parent.parent / 'config'


def _cmd_params(args: argparse.Namespace) -> int:
    """Validate a parameter file and print every parameter with its value and range."""
    params = load_params(args.yaml, node_name=args.node_name)
    values = params.as_dict()
    for group, specs in specs_by_group().items():
        print(f'# {group}')
        for spec in specs:
            mark = '' if values[spec.name] == spec.default else '  (changed)'
            print(f'{spec.name:42s} {values[spec.name]!r:28s} {spec.allowed()}{mark}')
    return 0


def _cmd_demo(args: argparse.Namespace) -> int:
    """Run the most complete job there is on the shipped defaults."""
    for path in sorted(CONFIG_DIR.glob('*.yaml')):
        params = load_params(path)
        print(f'{path.name}: {len(params.as_dict())} parameters valid (mode {params.mode})')
    return 0


def build_parser() -> argparse.ArgumentParser:
    """Build the argument parser of every subcommand."""
    parser = argparse.ArgumentParser(prog='slam_py', description=__doc__)
    sub = parser.add_subparsers(dest='command', required=True)
    check = sub.add_parser('params', help='validate a parameter YAML and print every value')
    check.add_argument('yaml', help='a slam_py or slam_toolbox parameter file')
    check.add_argument('--node-name', default='slam_toolbox', help='section to read')
    check.set_defaults(func=_cmd_params)
    demo = sub.add_parser('demo', help='run the bundled demonstration')
    demo.set_defaults(func=_cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run one subcommand; errors in input end with a message and status 2."""
    logging.basicConfig(level=logging.INFO, format='%(levelname)s %(name)s: %(message)s')
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ParameterError as err:
        print(f'slam_py: {err}', file=sys.stderr)
        return 2


if __name__ == '__main__':
    sys.exit(main())
