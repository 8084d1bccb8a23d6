"""
The public Python API: its names, their signatures, and that it never imports rclpy.

Signatures are written here literally: changing one is an API change and must be made in
this file on purpose, with the README's example.
"""

import inspect
import subprocess
import sys

import activeloc_ros as al
import numpy as np

SIGNATURES = {
    'load_mission': ['name_or_path'],
    'precompute': ['mission', 'progress', 'workers', 'global_mode', 'max_memory', 'window'],
    'save_policy': ['policy', 'path'],
    'load_policy': ['path', 'expected'],
    'cached_policy': ['mission', 'log'],
    'make_planner': ['kind', 'mission', 'policy', 'seed', 'views_per_target', 'max_misses',
                     'options'],
    'run_mission': ['mission', 'planner', 'seed', 'noise', 'truths', 'max_steps',
                    'gate_probability', 'dropout', 'on_step', 'estimator', 'pose_noise',
                    'detections', 'clutter_rate', 'association', 'world'],
    'draw_truths': ['mission', 'seed', 'max_sigma', 'mode'],
}
# Parameters added after the first release are keyword-only, so positional calls keep working.
KEYWORD_ONLY = {'draw_truths': ['mode'],
                'precompute': ['global_mode', 'max_memory', 'window'],
                'run_mission': ['detections', 'clutter_rate', 'association', 'world']}
TYPES = ('Action', 'Mission', 'MissionError', 'MissionResult', 'Planner', 'Policy',
         'PolicyFileError', 'TargetResult')


def test_the_public_names_and_their_signatures():
    assert set(al.__all__) == set(SIGNATURES) | set(TYPES) | {'PLANNERS'}
    for name, params in SIGNATURES.items():
        assert list(inspect.signature(getattr(al, name)).parameters) == params, name
    for name in TYPES:
        assert inspect.isclass(getattr(al, name)), name
    for name, params in KEYWORD_ONLY.items():
        signature = inspect.signature(getattr(al, name)).parameters
        assert [p for p in params if signature[p].kind == inspect.Parameter.KEYWORD_ONLY] \
            == params, name


def test_importing_the_api_does_not_import_ros():
    code = ('import sys, activeloc_ros; '
            'ros = sorted(m for m in sys.modules if m.split(".")[0] in ("rclpy", "rcl_interfaces")'
            ' or m.split(".")[0].endswith("_msgs")); print(ros)')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         check=True, timeout=60)
    assert out.stdout.strip() == '[]', out.stdout


def test_the_readme_example_runs(tmp_path, monkeypatch):
    # The module docstring's example, on a small mission: cached_policy solves and caches.
    monkeypatch.setenv('XDG_CACHE_HOME', str(tmp_path))
    mission = al.load_mission('paper_single')
    policy = al.cached_policy(mission, log=lambda *_: None)
    result = al.run_mission(mission, al.make_planner('dp', mission, policy), seed=1,
                            truths=al.draw_truths(mission, seed=1))
    assert result.completed and isinstance(result, al.MissionResult)
    assert [t.status for t in result.targets] == ['localized']
    # The same run from a saved and reloaded policy is the same mission.
    path = al.save_policy(policy, tmp_path / 'p.npz')
    planner = al.make_planner('dp', mission, al.load_policy(path, mission))
    again = al.run_mission(mission, planner, seed=1, truths=al.draw_truths(mission, seed=1))
    assert again.objective_H == result.objective_H
    np.testing.assert_array_equal(again.path, result.path)


def test_every_export_resolves_to_its_module():
    # The exports load lazily: each name must exist where the table says.
    import importlib
    for name in al.__all__:
        module = importlib.import_module(al._EXPORTS[name])
        assert getattr(al, name) is getattr(module, name), name
