"""
Command line interface: ``activeloc <command> ...`` (console script ``activeloc_ros.cli:main``).

Adding a command group: write ``_register_<name>(subparsers)`` that calls
``subparsers.add_parser(...)``, adds its arguments (``_add_mission_argument`` gives the
standard mission argument) and sets ``func=<handler>`` with ``set_defaults``; call it from
:func:`build_parser` in its marked spot. A handler takes the parsed ``argparse.Namespace``
and returns the exit code (0 = success). Import heavy modules, and anything that imports
rclpy, inside the handler so that ``activeloc --help`` and ``activeloc config`` stay fast
and ROS-free. Raise :class:`~activeloc_ros.core.config.MissionError` for bad input: main()
prints it as ``error: <message>`` and exits with status 2.
"""

import argparse
import os
import sys

from .core.config import list_presets, load_mission, MissionError, preset_path

EXIT_OK = 0
EXIT_USAGE = 2
EXIT_BROKEN_PIPE = 1
EXIT_INTERRUPTED = 130


def _add_mission_argument(parser: argparse.ArgumentParser, positional: bool = True):
    """Add the standard mission argument (dest ``mission``): a preset name or a YAML path."""
    help_text = ('preset name (see "activeloc config list") or path to a mission YAML '
                 'file; default: hex10')
    if positional:
        parser.add_argument('mission', nargs='?', default=None, metavar='NAME|PATH',
                            help=help_text)
    else:
        parser.add_argument('--mission', '-m', default=None, metavar='NAME|PATH',
                            help=help_text)


# ---------------------------------------------------------------------------------------------
# config


def _register_config(subparsers):
    parser = subparsers.add_parser(
        'config', help='show and list mission configurations',
        description='Inspect mission configurations (presets or YAML files).')
    commands = parser.add_subparsers(dest='config_command', metavar='SUBCOMMAND')
    commands.required = True

    show = commands.add_parser(
        'show', help='print the resolved canonical YAML of a mission',
        description='Load and validate a mission, then print its canonical YAML (sorted keys, '
                    'every default explicit) after a comment header with its source and '
                    'sha256. The output is itself a valid mission file with the same sha256.')
    _add_mission_argument(show)
    show.set_defaults(func=_cmd_config_show)

    listing = commands.add_parser(
        'list', help='list the available presets',
        description='List preset names and the files they resolve to.')
    listing.set_defaults(func=_cmd_config_list)


def _cmd_config_show(args) -> int:
    mission = load_mission(args.mission)
    source = mission.source
    if source.startswith('preset:'):
        source = f'{source} ({preset_path(source[len("preset:"):])})'
    sys.stdout.write(f'# source: {source}\n# sha256: {mission.sha256}\n')
    sys.stdout.write(mission.canonical_yaml)
    return EXIT_OK


def _cmd_config_list(args) -> int:
    names = list_presets()
    if not names:
        print('error: no presets found', file=sys.stderr)
        return EXIT_USAGE
    width = max(len(n) for n in names)
    for name in names:
        print(f'{name:<{width}}  {preset_path(name)}')
    return EXIT_OK


# ---------------------------------------------------------------------------------------------
# precompute (offline local/global DP solve into a policy file): _register_precompute here


# ---------------------------------------------------------------------------------------------
# sim (closed-loop simulation): _register_sim here


# ---------------------------------------------------------------------------------------------
# bench (benchmarks, e.g. M = 2..16 via core.scenarios.make_hex_mission): _register_bench here


# ---------------------------------------------------------------------------------------------
# entry point


def build_parser() -> argparse.ArgumentParser:
    """Return the ``activeloc`` argument parser with every registered command group."""
    parser = argparse.ArgumentParser(
        prog='activeloc',
        description='Active localization of static targets with a stereo camera: mission '
                    'configuration, offline planning, simulation and benchmarks.')
    subparsers = parser.add_subparsers(dest='command', metavar='COMMAND')
    subparsers.required = True
    _register_config(subparsers)
    # _register_precompute(subparsers)
    # _register_sim(subparsers)
    # _register_bench(subparsers)
    return parser


def main(argv=None) -> int:
    """
    Run the ``activeloc`` command line.

    :param argv: arguments without the program name (default: ``sys.argv[1:]``).
    :return: the exit status (argparse usage errors raise SystemExit(2) themselves).
    """
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except MissionError as exc:
        print(f'error: {exc}', file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return EXIT_INTERRUPTED
    except BrokenPipeError:
        # Output piped into e.g. `head`: stop quietly, without a second error at exit
        # (the recipe of the Python docs, "Note on SIGPIPE").
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return EXIT_BROKEN_PIPE


if __name__ == '__main__':
    sys.exit(main())
