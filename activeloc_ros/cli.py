"""
Command line interface: ``activeloc <command> ...`` (console script ``activeloc_ros.cli:main``).

Adding a command group: write ``_register_<name>(subparsers)`` that calls
``subparsers.add_parser(...)``, adds its arguments (``_add_mission_argument`` gives the
standard mission argument) and sets ``func=<handler>`` with ``set_defaults``; call it from
:func:`build_parser` in its marked spot. A handler takes the parsed ``argparse.Namespace``
and returns the exit code (0 = success). Import heavy modules, and anything that imports
rclpy, inside the handler so that ``activeloc --help`` and ``activeloc config`` stay fast
and ROS-free. Raise :class:`~activeloc_ros.mission.config.MissionError` for bad input: main()
prints it as ``error: <message>`` and exits with status 2.
"""

import argparse
import os
import sys

from activeloc_ros.bench.pose_options import add_pose_arguments
from activeloc_ros.mission.config import list_presets, load_mission, MissionError, preset_path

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
# precompute (offline local/global DP solve into a policy file)


def _register_precompute(subparsers):
    parser = subparsers.add_parser(
        'precompute', help='solve the local and global DPs into a policy file',
        description='Solve the local DP of every distinct target grid, the local '
                    'trajectories and the global DP of a mission, and write a validated '
                    'policy file (.npz, written atomically).')
    _add_mission_argument(parser)
    parser.add_argument('-o', '--output', required=True, metavar='FILE',
                        help='policy file to write (.npz)')
    parser.add_argument('--json', action='store_true',
                        help='print exactly one JSON object with the statistics on stdout')
    _add_global_arguments(parser)
    parser.set_defaults(func=_cmd_precompute)


def _add_global_arguments(parser: argparse.ArgumentParser):
    """Add --global, --max-memory and --window (the global planner and its budget)."""
    parser.add_argument('--global', dest='global_mode', default='auto', metavar='MODE',
                        help='global planner: exact (the exact global DP; refused at once '
                             'when its estimated memory is over the budget), approx (a '
                             'receding window of the exact DP, re-solved at each switch) or '
                             'auto (exact within the budget, else approx; the default)')
    parser.add_argument('--max-memory', default=None, metavar='SIZE',
                        help='memory budget of an exact solve, e.g. 4GB, 512MB, 1.5GiB '
                             '(default: half of physical memory, or of a cgroup or ulimit '
                             'limit below it)')
    parser.add_argument('--window', type=str, default=None, metavar='W',
                        help='targets in one window of the approximate planner (default 8)')


def _global_options(args) -> dict:
    """Return precompute's global_mode, max_memory and window; MissionError naming a bad one."""
    from activeloc_ros.solver.memory import parse_size
    from activeloc_ros.solver.precompute import check_global_mode
    from activeloc_ros.solver.window_dp import check_window
    try:
        mode = check_global_mode(args.global_mode)
    except ValueError as exc:
        raise MissionError('--global', '', str(exc)) from None
    try:
        budget = None if args.max_memory is None else parse_size(args.max_memory)
    except ValueError as exc:
        raise MissionError('--max-memory', '', str(exc)) from None
    window = None
    if args.window is not None:
        try:
            try:
                value = int(args.window)
            except ValueError:
                value = args.window  # check_window names it
            window = check_window(value)
        except ValueError as exc:
            raise MissionError('--window', '', str(exc)) from None
    return {'global_mode': mode, 'max_memory': budget, 'window': window}


def _cmd_precompute(args) -> int:
    from activeloc_ros.offline import run_precompute
    return run_precompute(args.mission, args.output, as_json=args.json,
                          **_global_options(args))


# ---------------------------------------------------------------------------------------------
# sim (closed-loop simulation)


def _register_sim(subparsers):
    parser = subparsers.add_parser(
        'sim', help='run a mission end to end through the four nodes in one process',
        description='Precompute (or reuse a cached policy with the same mission hash), start '
                    'robot_sim, stereo_sensor, kf and planner in one process on one executor, '
                    'run the mission to completion and write OUT/summary.json and '
                    'OUT/mission.png. Fast DDS uses shared memory only unless the '
                    'environment chooses a transport.')
    _add_mission_argument(parser)
    parser.add_argument('--policy', metavar='FILE', default=None,
                        help='policy file to use (default: cached or solved now)')
    parser.add_argument('--out', metavar='DIR', default='sim_out',
                        help='output folder (default: sim_out)')
    parser.add_argument('--seed', type=int, default=0, help='noise seed (default: 0)')
    parser.add_argument('--noise', choices=('gaussian', 'pixel'), default='pixel',
                        help='stereo noise mode: pixel (real stereo noise in the images, '
                             'the default) or gaussian (the model of the paper, to '
                             'reproduce it)')
    parser.add_argument('--planner', default='dp', metavar='NAME',
                        help='planner: dp, greedy, nearest, random, arvi or one an installed '
                             'package registers (entry-point group activeloc_ros.planners; '
                             'default: dp)')
    parser.add_argument('--time-scale', type=float, default=200.0,
                        help='simulated seconds per wall second for the robot (default: 200)')
    parser.add_argument('--timeout', type=float, default=600.0,
                        help='wall-clock limit in seconds (default: 600)')
    parser.add_argument('--dropout', type=float, default=0.0,
                        help='probability that a visible target yields nothing (default: 0)')
    parser.add_argument('--estimator', choices=('world', 'pixel'), default=None,
                        help="kf node's measurement model (default: pixel for pixel noise, "
                             'world for gaussian)')
    parser.add_argument('--stop-short', type=float, default=0.0, metavar='M',
                        help='imperfect robot: stop up to M metres short of each goal '
                             '(default: 0)')
    parser.add_argument('--abort', type=float, default=0.0, metavar='P',
                        help='imperfect robot: give a goal up mid-way with probability P '
                             '(default: 0)')
    parser.add_argument('--detections', choices=('requested', 'all'), default='requested',
                        help='requested: the sensor measures the target it is told to look at '
                             '(default); all: it is a camera that reports every target in '
                             'view, unnamed, and the kf associates them')
    parser.add_argument('--clutter', type=float, default=0.0, metavar='RATE',
                        help='with --detections all: false detections per picture, simulated '
                             'and assumed by the kf (default: 0)')
    parser.add_argument('--association', choices=('jpda', 'gnn'), default='jpda',
                        help='with --detections all: how the kf associates (default: jpda)')
    parser.add_argument('--rate-hz', type=float, default=0.0, metavar='HZ',
                        help='with --detections all: also take pictures at this rate, per wall '
                             'second (default: 0, on request only)')
    parser.add_argument('--resume', action='store_true',
                        help='go on from the state files of an interrupted run in OUT/state '
                             '(default: start afresh)')
    parser.add_argument('--quiet', action='store_true', help='no progress output')
    parser.set_defaults(func=_cmd_sim)


def _cmd_sim(args) -> int:
    from activeloc_ros.solver.policy_file import PolicyFileError
    from activeloc_ros.in_process import run_sim
    if not 0.0 <= args.dropout <= 1.0:
        raise MissionError('--dropout', '', f'must be in [0, 1], got {args.dropout}')
    if not 0.1 <= args.time_scale <= 1e4:
        raise MissionError('--time-scale', '', f'must be in [0.1, 1e4], got {args.time_scale}')
    if args.seed < 0:
        raise MissionError('--seed', '', f'must be >= 0, got {args.seed}')
    if not 0.0 <= args.abort <= 1.0:
        raise MissionError('--abort', '', f'must be in [0, 1], got {args.abort}')
    if not 0.0 <= args.stop_short <= 1000.0:
        raise MissionError('--stop-short', '', f'must be in [0, 1000], got {args.stop_short}')
    if not 0.0 <= args.clutter <= 100.0:
        raise MissionError('--clutter', '', f'must be in [0, 100], got {args.clutter}')
    if not 0.0 <= args.rate_hz <= 100.0:
        raise MissionError('--rate-hz', '', f'must be in [0, 100], got {args.rate_hz}')
    from activeloc_ros.planners.registry import available_planners
    if args.planner not in available_planners():
        raise MissionError('--planner', '', f'must be one of {", ".join(available_planners())}, '
                                            f'got {args.planner!r}')
    if args.detections == 'requested' and (args.clutter or args.rate_hz):
        raise MissionError('--clutter/--rate-hz', '', 'need --detections all (a sensor told '
                                                      'which target to look at sees no clutter)')
    try:
        summary = run_sim(args.mission, args.policy, args.out, seed=args.seed,
                          noise=args.noise, planner=args.planner, time_scale=args.time_scale,
                          timeout_s=args.timeout, progress=not args.quiet,
                          dropout=args.dropout, estimator=args.estimator,
                          stop_short=args.stop_short, abort=args.abort, resume=args.resume,
                          detections=args.detections, clutter_rate=args.clutter,
                          association=args.association, rate_hz=args.rate_hz)
    except PolicyFileError as exc:
        print(f'error: {exc}', file=sys.stderr)
        return EXIT_USAGE
    worst = max((t['error_m'] for t in summary['targets']), default=0.0)
    print(f"{summary['mission']}: {'completed' if summary['completed'] else 'INCOMPLETE'}"
          f" ({summary['done_reason']}); {summary['steps']} observations, "
          f"distance {summary['distance_m']:.1f} m, H = {summary['objective_H']:.4f}, "
          f"max error {worst:.4f} m, {summary['wall_seconds']:.1f} s wall; "
          f'wrote {args.out}/summary.json and {args.out}/mission.png')
    # Stopped by SIGINT/SIGTERM is a normal end (partial summary written); a timeout is not.
    return EXIT_OK if summary['completed'] or summary['interrupted_by'] else 1


# ---------------------------------------------------------------------------------------------
# bench (benchmarks)


def _register_bench(subparsers):
    parser = subparsers.add_parser(
        'bench', help='benchmarks (solver scaling, ...)',
        description='Benchmarks. Numbers are measured on this machine; nothing is asserted.')
    commands = parser.add_subparsers(dest='bench_command', metavar='SUBCOMMAND')
    commands.required = True
    solver = commands.add_parser(
        'solver', help='states, seconds and peak memory of the solves for M = 2..16',
        description='Precompute hexagonal-lattice (or random) missions for each M, each in a '
                    'fresh process, and report local/global states, seconds, peak RSS and '
                    'the global mode that ran (and the exact estimate) as a markdown table '
                    'and JSON.')
    solver.add_argument('--targets', default='2-16', metavar='RANGE',
                        help='M values, e.g. "2-16" or "4,10,14" (default: 2-16)')
    _add_global_arguments(solver)
    solver.add_argument('--layout', default='hex', choices=('hex', 'random'),
                        help='missions: hex lattices (make_hex_mission, the default) or random '
                             'layouts (random_layout_mission(M, seed=0))')
    solver.add_argument('--repeats', type=int, default=1,
                        help='runs per M; the median total is reported (default: 1)')
    solver.add_argument('-o', '--output', default='bench/solver.json', metavar='FILE',
                        help='JSON output (default: bench/solver.json)')
    solver.set_defaults(func=_cmd_bench_solver)

    planners = commands.add_parser(
        'planners', help='compare the DP planner with the baselines over seeds',
        description='Run every planner on the same seeds (same true targets, same noise '
                    'streams) through the direct mission loop and report mean and 95 % CI '
                    'of H, final errors, distance, measurements, planning time and failed '
                    'targets, as JSON and a markdown table headed by the truth mode and '
                    'layout.')
    _add_mission_argument(planners)
    planners.add_argument('--seeds', type=int, default=30, help='seeds 0..N-1 (default: 30)')
    planners.add_argument('--noise', choices=('gaussian', 'pixel', 'both'), default='both',
                          help='noise mode(s) (default: both)')
    planners.add_argument('--planners', default='dp,greedy,nearest,random',
                          help='comma-separated planners: dp, greedy, nearest, random, arvi or '
                               'an entry point of group activeloc_ros.planners (default: '
                               'dp,greedy,nearest,random)')
    planners.add_argument('--budgets', default=None, metavar='S,S,...',
                          help="arvi's wall-clock seconds per decision, one run each (e.g. "
                               '0.01,0.1,1.0), reported beside dp (default: its 1 s)')
    _add_truths_argument(planners)
    planners.add_argument('--layout', type=_layout_type, default='preset',
                          metavar='preset|random:M',
                          help='preset: the mission itself; random:M: on seed s a random '
                               'layout of M targets (random_layout_mission(M, seed=s)) with '
                               'the mission as its base and its own policy (default: preset)')
    planners.add_argument('-o', '--out', default='bench', metavar='DIR',
                          help='output folder for planners.json/.md/.jsonl (one JSON line a '
                               'mission, for bench replay; default: bench)')
    planners.set_defaults(func=_cmd_bench_planners)

    replay = commands.add_parser(
        'replay', help='run the missions of a planners.jsonl again, check the outcomes',
        description='Run every mission line of a bench planners JSON lines file again (same '
                    'planner, options, seed, noise, truths and mission) and check that each '
                    'outcome is bit-identical; arvi is replayed with the expansions it '
                    'recorded per decision as its budgets. Exit status 1 if any differs.')
    replay.add_argument('file', metavar='FILE', help='a planners.jsonl')
    replay.set_defaults(func=_cmd_bench_replay)

    estimators = commands.add_parser(
        'estimators', help='world-frame KF vs pixel-space estimators: NEES, lost targets',
        description='Run the DP policy in closed loop with each estimator on the same seeds '
                    '(same true targets and noise streams) and report the NEES distribution, '
                    'the fractions beyond the 95 % and 99.9 % ellipses, lost targets '
                    '(error > 1 m), final errors, measurements and misses, as JSON, a '
                    'markdown table and a NEES plot.')
    _add_mission_argument(estimators)
    estimators.add_argument('--noise', choices=('gaussian', 'pixel'), default='pixel',
                            help='noise mode (default: pixel)')
    estimators.add_argument('--seeds', type=int, default=200,
                            help='seeds 0..N-1 (default: 200)')
    _add_truths_argument(estimators)
    add_pose_arguments(estimators)
    estimators.add_argument('--out', default='bench/estimators', metavar='DIR',
                            help='output folder (default: bench/estimators)')
    estimators.set_defaults(func=_cmd_bench_estimators)

    frontend = commands.add_parser(
        'frontend', help='stereo front end (every target in view, clutter) vs told-which-target',
        description='Run the DP policy with the sensor told which target to look at, and with '
                    'a camera that reports every target in view and a Poisson number of false '
                    'detections per picture through the front end (jpda or gnn), on the same '
                    'seeds and truths (whole prior), for a preset and a close layout; report '
                    'localized targets, NEES beyond 99.9 %, H, pictures, mis-associated '
                    'detections (with a 95 % bootstrap interval over the missions) and the '
                    'calibration of the association probabilities.')
    _add_mission_argument(frontend)
    frontend.add_argument('--seeds', type=int, default=20,
                          help='seeds K..K+N-1, K from --first-seed (default: 20)')
    frontend.add_argument('--first-seed', type=int, default=0, metavar='K',
                          help='first seed, to extend an earlier run (default: 0)')
    frontend.add_argument('--layouts', default='preset,close:6', metavar='LIST',
                          help='comma-separated: preset (the mission) and/or close:M '
                               '(default: preset,close:6)')
    frontend.add_argument('--clutter', default='0,1,5', metavar='LIST',
                          help='false detections per picture (default: 0,1,5)')
    frontend.add_argument('--association', default='jpda,gnn', metavar='LIST',
                          help='jpda and/or gnn (default: jpda,gnn)')
    frontend.add_argument('--noise', choices=('gaussian', 'pixel'), default='pixel',
                          help='noise mode (default: pixel)')
    frontend.add_argument('--estimator', choices=('world', 'pixel'), default='pixel',
                          help='filter after hand-over (default: pixel)')
    frontend.add_argument('--out', default='bench/frontend', metavar='DIR',
                          help='output folder (default: bench/frontend)')
    frontend.set_defaults(func=_cmd_bench_frontend)

    gap = commands.add_parser(
        'gap', help='the approximate global planner against the exact one, mission by mission',
        description='On missions the exact DP solves (hex lattices, one per M, on SEEDS truth '
                    'seeds; random layouts, SEEDS per M, each on its own seed; truths from the '
                    'whole prior, the same for every plan), run the exact plan, the receding '
                    'window (W = min(WINDOW, M - 1)) and a control (the exact DP with rho x '
                    "(1 + EPS)) in the direct loop and follow each in the DP's noise-free "
                    'model; report per mission H, the gap to exact, identical decisions and '
                    'localized targets, and the mean gap (95 % CI), summed H, worst mission '
                    'and identical share (gap.jsonl, gap.json, gap.md).')
    gap.add_argument('--hex', default='4-14', metavar='RANGE|none',
                     help='hex lattice M values, e.g. "4-14" or "6,10" (default: 4-14)')
    gap.add_argument('--random', default='6-12', metavar='RANGE|none',
                     help='random layout M values (default: 6-12)')
    gap.add_argument('--seeds', type=int, default=10,
                     help='truth seeds per hex M and layouts per random M (default: 10)')
    gap.add_argument('--noise', choices=('gaussian', 'pixel', 'both'), default='both',
                     help='noise mode(s) (default: both)')
    gap.add_argument('--window', type=int, default=None, metavar='W',
                     help='window of the approximate planner, used as min(W, M - 1) '
                          '(default: 8)')
    gap.add_argument('--no-cap', action='store_true',
                     help='use W as given, not min(W, M - 1) (W >= M is the exact DP)')
    gap.add_argument('--control', type=float, default=1e-3, metavar='EPS',
                     help='the control: exact with rho x (1 + EPS); 0: no control '
                          '(default: 1e-3)')
    gap.add_argument('--model-only', action='store_true',
                     help='only follow the plans in the model (no closed loop)')
    gap.add_argument('--quick', action='store_true',
                     help='a few small missions (hex 3-4, random 4, 2 seeds) instead of the '
                          'ranges, for a smoke run')
    gap.add_argument('-o', '--out', default='bench/gap', metavar='DIR',
                     help='output folder for gap.jsonl/.json/.md (default: bench/gap)')
    gap.set_defaults(func=_cmd_bench_gap)

    figures = commands.add_parser(
        'figures', help="regenerate the paper's figures (PNG)",
        description='Regenerate Fig. 1-4 of the paper with this package (DP planner, direct '
                    'mission loop, seeded) as PNG files in OUTDIR.')
    figures.add_argument('outdir', metavar='OUTDIR', help='folder for the PNG files')
    figures.add_argument('--seeds', type=int, default=20,
                         help='seeds per rho in the Fig. 2 sweep (default: 20)')
    figures.set_defaults(func=_cmd_bench_figures)


def _add_truths_argument(parser: argparse.ArgumentParser):
    parser.add_argument('--truths', type=_truths_type, default='full',
                        metavar='full|truncated|offset:K',
                        help='true targets: full (drawn from the whole prior, the default), '
                             "truncated (within 1.5 sigma, as the presets' were) or "
                             'offset:K (exactly K sigma from the prior mean)')


def _truths_type(text: str) -> str:
    """Return the canonical truth mode of `text`; an argparse error if it is not one."""
    from activeloc_ros.mission.scenarios import parse_truths
    try:
        return str(parse_truths(text))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _layout_type(text: str) -> str:
    """Return `text` if it is a layout (preset or random:M); an argparse error if not."""
    from activeloc_ros.mission.layouts import parse_layout
    try:
        parse_layout(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def _parse_range(text: str):
    values = []
    for part in text.split(','):
        lo, _, hi = part.partition('-')
        try:
            lo_i, hi_i = int(lo), int(hi or lo)
        except ValueError:
            raise MissionError('--targets', '', f'not a range of integers: {text!r}') from None
        values.extend(range(lo_i, hi_i + 1))
    from activeloc_ros.mission.model import MAX_TARGETS
    if not values or min(values) < 1 or max(values) > MAX_TARGETS:
        raise MissionError('--targets', '', f'M must be within 1..{MAX_TARGETS}, got {text!r}')
    return values


def _positive_seeds(n: int) -> int:
    if n < 1:
        raise MissionError('--seeds', '', f'must be >= 1, got {n}')
    return n


def _cmd_bench_planners(args) -> int:
    from pathlib import Path
    from activeloc_ros.bench import planners
    import math
    from activeloc_ros.planners.registry import available_planners
    kinds = [k.strip() for k in args.planners.split(',') if k.strip()]
    unknown = [k for k in kinds if k not in available_planners()]
    if not kinds or unknown:
        raise MissionError('--planners', '', f'unknown planner(s) {unknown or kinds}')
    budgets = None
    if args.budgets is not None:
        try:
            budgets = [float(b) for b in args.budgets.split(',') if b.strip()]
        except ValueError:
            raise MissionError('--budgets', '', f'not numbers: {args.budgets!r}') from None
        if not budgets or not all(0.0 < b < math.inf for b in budgets):
            raise MissionError('--budgets', '', f'must be seconds > 0, got {args.budgets!r}')
        if 'arvi' not in kinds:
            raise MissionError('--budgets', '', 'are for arvi: add it to --planners')
    return planners.main(args.mission, _positive_seeds(args.seeds), args.noise, kinds,
                         Path(args.out), truths=args.truths, layout=args.layout,
                         budgets=budgets)


def _cmd_bench_replay(args) -> int:
    from activeloc_ros.bench import planners
    differ = planners.replay(args.file)
    print(f'{differ} outcome(s) differ' if differ else 'every outcome is identical')
    return 1 if differ else 0


def _cmd_bench_estimators(args) -> int:
    from pathlib import Path
    from activeloc_ros.bench import estimators
    return estimators.main(args.mission, _positive_seeds(args.seeds), args.noise,
                           Path(args.out), truths=args.truths,
                           pose_noise=estimators.pose_noise_from_args(args))


def _cmd_bench_frontend(args) -> int:
    from pathlib import Path
    from activeloc_ros.bench import frontend
    from activeloc_ros.mission.layouts import parse_layout
    from activeloc_ros.perception.frontend import check_association, check_clutter_rate
    try:
        layouts = [k.strip() for k in args.layouts.split(',') if k.strip()]
        for layout in layouts:
            parse_layout(layout, kinds=('close',))
        clutter = [check_clutter_rate(k) for k in args.clutter.split(',') if k.strip()]
        associations = [check_association(k.strip()) for k in args.association.split(',')
                        if k.strip()]
    except ValueError as exc:
        raise MissionError('bench frontend', '', str(exc)) from None
    if not layouts or not associations:
        raise MissionError('bench frontend', '', '--layouts and --association must not be '
                                                 'empty')
    if args.first_seed < 0:
        raise MissionError('--first-seed', '', f'must be >= 0, got {args.first_seed}')
    return frontend.main(args.mission, _positive_seeds(args.seeds), Path(args.out), layouts,
                         clutter, associations, args.noise, args.estimator, args.first_seed)


def _cmd_bench_figures(args) -> int:
    from pathlib import Path
    from activeloc_ros.bench import figures
    figures.main(Path(args.outdir), seeds=_positive_seeds(args.seeds))
    return EXIT_OK


def _cmd_bench_gap(args) -> int:
    from pathlib import Path
    import math
    from activeloc_ros.bench import gap
    from activeloc_ros.solver.window_dp import check_window, DEFAULT_WINDOW

    def ms(option, text):
        if text.strip().lower() == 'none':
            return []
        values = _parse_range(text)
        try:
            return [gap.check_m(m) for m in values]
        except ValueError as exc:
            raise MissionError(option, '', str(exc)) from None

    if args.quick:
        hex_ms, random_ms, seeds = gap.QUICK['hex'], gap.QUICK['random'], gap.QUICK['seeds']
    else:
        hex_ms, random_ms = ms('--hex', args.hex), ms('--random', args.random)
        seeds = _positive_seeds(args.seeds)
    if not hex_ms and not random_ms:
        raise MissionError('--hex/--random', '', 'no missions: both are none')
    try:
        window = check_window(DEFAULT_WINDOW if args.window is None else args.window)
    except ValueError as exc:
        raise MissionError('--window', '', str(exc)) from None
    if not (math.isfinite(args.control) and 0.0 <= args.control < 1.0):
        raise MissionError('--control', '', f'must be in [0, 1), got {args.control!r}')
    noises = list(gap.NOISES) if args.noise == 'both' else [args.noise]
    return gap.main(Path(args.out), hex_ms=list(hex_ms), random_ms=list(random_ms),
                    seeds=seeds, noises=noises, window=window, control=args.control,
                    cap=not args.no_cap, model_only=args.model_only)


def _cmd_bench_solver(args) -> int:
    from pathlib import Path
    from activeloc_ros.bench import solver
    if args.repeats < 1:
        raise MissionError('--repeats', '', f'must be >= 1, got {args.repeats}')
    return solver.main(_parse_range(args.targets), args.repeats, Path(args.output),
                       layout=args.layout, **_global_options(args))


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
    _register_precompute(subparsers)
    _register_sim(subparsers)
    _register_bench(subparsers)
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
