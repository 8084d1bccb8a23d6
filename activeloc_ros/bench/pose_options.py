"""
The pose noise options of ``activeloc bench estimators``.

Argparse only: the CLI imports this on every call, so nothing heavy is imported here.
"""

import argparse
import math
from typing import List


def _triple(text: str) -> List[float]:
    """Return 'SX,SY,SYAW' as 3 finite numbers >= 0; an argparse error if it is not."""
    try:
        values = [float(v) for v in text.split(',')]
    except ValueError:
        values = []
    if len(values) != 3 or not all(math.isfinite(v) and v >= 0.0 for v in values):
        raise argparse.ArgumentTypeError(f'expected SX,SY,SYAW (3 numbers >= 0: m, m, rad), '
                                         f'got {text!r}')
    return values


def add_pose_arguments(parser) -> None:
    """Add the pose noise options of `activeloc bench estimators` to an argparse parser."""
    parser.add_argument('--pose-noise', type=_triple, metavar='SX,SY,SYAW',
                        help='white rig pose noise per picture: standard deviations (m, m, '
                             'rad); the filters are told it unless --pose-told says otherwise')
    parser.add_argument('--pose-bias-stddev', type=_triple, metavar='SX,SY,SYAW',
                        help='a constant pose bias per mission drawn with these standard '
                             'deviations (its own seeded stream)')
    parser.add_argument('--pose-told', type=_triple, metavar='SX,SY,SYAW',
                        help='pose standard deviations the filters are told (default: '
                             '--pose-noise; 0,0,0: the pose taken as exact)')
    parser.add_argument('--pose-told-bias', action='store_true',
                        help='also tell the filters the bias variance, as white noise')
