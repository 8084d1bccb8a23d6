"""
One registry of the planners by name: what `make_planner`, bench planners and the node offer.

The built-in planners are :data:`PLANNERS`. Other packages add planners without editing
this one, through the entry-point group ``activeloc_ros.planners`` (:data:`ENTRY_POINT_GROUP`):
each entry point's name is the planner's name and its object a factory

    factory(mission, policy=None, seed=0, **options) -> Planner

called with the mission, the DP policy when one was built (bench planners builds it when
``dp`` or an entry-point planner runs), the seed, and the options given to
:func:`make_planner` (``max_misses`` and ``views_per_target`` only when given). For example,
in the other package's ``pyproject.toml``::

    [project.entry-points."activeloc_ros.planners"]
    one_look = "my_planners:make_one_look"

The built-in names are reserved: an entry point that reuses one is ignored (with a warning).
Entry points are read when asked for (:func:`available_planners`), so a package installed
after this module was imported is seen.
"""

from importlib import metadata
from typing import Callable, Dict, Optional, Tuple
import warnings

from activeloc_ros.planners import baselines
from activeloc_ros.planners.arvi import ArviPlanner
from activeloc_ros.planners.base import Planner
from activeloc_ros.planners.dp import DPPlanner
from activeloc_ros.solver.policy import Policy

PLANNERS = ('dp', 'greedy', 'nearest', 'random', 'arvi')
"""The built-in planners."""

ENTRY_POINT_GROUP = 'activeloc_ros.planners'
ARVI_OPTIONS = ('budget_s', 'horizon', 'delta', 'epsilon', 'expansions', 'prune')
"""The options of 'arvi' (:class:`~activeloc_ros.planners.arvi.ArviPlanner`)."""


def planner_entry_points() -> Dict[str, metadata.EntryPoint]:
    """Return the entry points of group ``activeloc_ros.planners`` by name, built-ins left out."""
    found = {}
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        if ep.name in PLANNERS:
            warnings.warn(f'entry point {ep.name!r} ({ep.value}) of group '
                          f'{ENTRY_POINT_GROUP!r} reuses a built-in planner name: ignored',
                          RuntimeWarning, stacklevel=2)
            continue
        found.setdefault(ep.name, ep)  # the first on sys.path wins, as for imports
    return found


def available_planners() -> Tuple[str, ...]:
    """Return the built-in planners, then the entry points' in name order."""
    return PLANNERS + tuple(sorted(planner_entry_points()))


def make_planner(kind: str, mission, policy: Optional[Policy] = None, seed: int = 0,
                 views_per_target: Optional[int] = None, max_misses: Optional[int] = None,
                 **options) -> Planner:
    """
    Build a planner by name: a built-in one (:data:`PLANNERS`) or an entry point's.

    'dp' needs `policy`; 'random' uses `seed`. 'arvi' takes the options ``budget_s``
    (wall-clock seconds a decision, default 1), ``horizon``, ``delta``, ``epsilon``,
    ``expansions`` (an expansion budget instead of, or besides, the seconds) and
    ``prune``. An entry-point planner gets the options as they are (module docstring).

    :param views_per_target: views per target of the 'nearest' and 'random' baselines
        (default 6).
    :raises ValueError: an unknown planner, or an option the planner does not take.
    """
    if kind in PLANNERS:
        allowed = ARVI_OPTIONS if kind == 'arvi' else ()
        unknown = sorted(set(options) - set(allowed))
        if unknown:
            raise ValueError(f'planner {kind!r} takes no option {", ".join(unknown)}'
                             + (f' (its options: {", ".join(allowed)})' if allowed else ''))
    n_views = 6 if views_per_target is None else views_per_target
    if kind == 'dp':
        if policy is None:
            raise ValueError("planner 'dp' needs a policy")
        return DPPlanner(policy, max_misses)
    if kind == 'greedy':
        return baselines.GreedyPlanner(mission, max_misses)
    if kind == 'nearest':
        return baselines.NearestFirstPlanner(mission, n_views, max_misses)
    if kind == 'random':
        return baselines.RandomPlanner(mission, n_views, seed, max_misses)
    if kind == 'arvi':
        return ArviPlanner(mission, max_misses=max_misses, **options)
    factory = _factory(kind)
    if max_misses is not None:
        options['max_misses'] = max_misses
    if views_per_target is not None:
        options['views_per_target'] = views_per_target
    planner = factory(mission, policy=policy, seed=seed, **options)
    if not isinstance(planner, Planner):
        raise TypeError(f'planner {kind!r}: its factory returned {type(planner).__name__}, '
                        f'not a Planner')
    return planner


def _factory(kind: str) -> Callable[..., Planner]:
    eps = planner_entry_points()
    if kind not in eps:
        raise ValueError(f'planner must be one of {PLANNERS + tuple(sorted(eps))}, '
                         f'got {kind!r}')
    return eps[kind].load()
