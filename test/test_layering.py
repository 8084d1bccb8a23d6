"""
Which layer may import which: an AST check of every module of the package.

Layers, bottom to top (README, "How it works"): mission, world (occupancy maps and grid
paths) and persistence, which import nothing of the package above them -> estimation ->
solver -> planners -> direct_loop / offline / plotting -> nodes -> in_process / bench -> cli.
A module may import its own layer and the layers below it, never above. Nothing outside
``nodes/`` and ``in_process`` imports rclpy or a ROS message package, and the import graph
of the package (lazy imports inside functions included) has no circle.
"""

import ast
import functools
import pathlib

import pytest

PACKAGE = pathlib.Path(__file__).resolve().parents[1] / 'activeloc_ros'

# First component of the module path under activeloc_ros -> rank; higher ranks sit on top.
RANKS = {
    '__init__': 9, 'persistence': 0, 'mission': 0, 'world': 0, 'estimation': 1, 'perception': 2,
    'solver': 2, 'planners': 3,
    'direct_loop': 4, 'offline': 4, 'plotting': 4, 'nodes': 5, 'in_process': 6, 'bench': 6,
    'cli': 7,
}
ROS_ALLOWED = ('nodes', 'in_process')
ROS_PACKAGES = ('rclpy', 'rcl_interfaces', 'lifecycle_msgs', 'builtin_interfaces')


def _modules():
    """Return {dotted module name: path} of every module of the package."""
    out = {}
    for path in sorted(PACKAGE.rglob('*.py')):
        parts = path.relative_to(PACKAGE.parent).with_suffix('').parts
        if parts[-1] == '__init__':
            parts = parts[:-1]
        out['.'.join(parts)] = path
    return out


@functools.lru_cache(maxsize=None)
def _imports(path):
    """Return the absolute module names `path` imports (top level and inside functions)."""
    tree = ast.parse(path.read_text(encoding='utf-8'), str(path))
    names = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names += [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                raise AssertionError(f'{path}: relative import (use absolute imports)')
            names.append(node.module)
            # `from activeloc_ros.x import y` may name the module activeloc_ros.x.y.
            names += [f'{node.module}.{alias.name}' for alias in node.names]
    return tuple(names)


def _layer(module):
    parts = module.split('.')
    return parts[1] if len(parts) > 1 else '__init__'


MODULES = _modules()


@functools.lru_cache(maxsize=None)
def _package_edges():
    """Return {module: set of package modules it imports}."""
    edges = {}
    for module, path in MODULES.items():
        edges[module] = {name for name in _imports(path) if name in MODULES and name != module}
    return edges


def test_every_module_has_a_layer():
    unknown = sorted({_layer(m) for m in MODULES if m != 'activeloc_ros'} - set(RANKS))
    assert not unknown, f'modules without a layer in RANKS: {unknown}'


@pytest.mark.parametrize('module', sorted(MODULES))
def test_a_module_imports_only_its_layer_and_below(module):
    if module == 'activeloc_ros':
        return  # the public API re-exports from every ROS-free layer
    rank = RANKS[_layer(module)]
    above = sorted(name for name in _package_edges()[module]
                   if name != 'activeloc_ros' and RANKS[_layer(name)] > rank)
    assert not above, f'{module} (layer {_layer(module)}) imports from above: {above}'


@pytest.mark.parametrize('module', sorted(MODULES))
def test_only_the_nodes_import_ros(module):
    if _layer(module) in ROS_ALLOWED:
        return
    ros = sorted({name for name in _imports(MODULES[module])
                  if name.split('.')[0] in ROS_PACKAGES or name.split('.')[0].endswith('_msgs')})
    assert not ros, f'{module} imports ROS: {ros}'


def test_the_import_graph_has_no_circle():
    edges = _package_edges()
    state, stack = {}, []

    def visit(module):
        state[module] = 'open'
        stack.append(module)
        for name in sorted(edges[module]):
            if name == 'activeloc_ros':
                continue  # a package's __init__ runs before its modules; not an edge back
            if state.get(name) == 'open':
                cycle = stack[stack.index(name):] + [name]
                raise AssertionError('import circle: ' + ' -> '.join(cycle))
            if name not in state:
                visit(name)
        stack.pop()
        state[module] = 'done'

    for module in sorted(edges):
        if module not in state:
            visit(module)


def test_the_checks_see_a_violation(tmp_path):
    # The AST reading itself: a lazy rclpy import and an upward import are both found.
    source = tmp_path / 'bad.py'
    source.write_text('def f():\n    import rclpy\n    from activeloc_ros.nodes import '
                      'interface\n', encoding='utf-8')
    names = _imports(source)
    assert 'rclpy' in names and 'activeloc_ros.nodes.interface' in names
