# Copyright 2026 activeloc_ros maintainers
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

from pathlib import Path
import subprocess
import sys

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]

# ament_flake8 lints the current directory and already skips directories whose name starts
# with '.' or '_' (.venv, .ci, .git, __pycache__); build products are excluded by name.
EXCLUDES = ['build', 'install', 'log', 'venv', 'mutants']  # mutants: mutmut's working copy
# flake8 checks files in a pool of forked processes. Forked from this test process, which
# by now holds the threads of earlier tests' DDS participants, a child can hang on a lock
# held by one of them at the fork (seen: 300 s and no result, against 5 s alone). So it runs
# in a fresh interpreter.
RUN = 'import sys; from ament_flake8.main import main; sys.exit(main(sys.argv[1:]))'


@pytest.mark.flake8
@pytest.mark.linter
def test_flake8():
    result = subprocess.run([sys.executable, '-c', RUN, '--exclude', *EXCLUDES],
                            cwd=REPO_ROOT, capture_output=True, text=True, timeout=240)
    assert result.returncode == 0, \
        f'code style errors / warnings:\n{result.stdout}\n{result.stderr}'
