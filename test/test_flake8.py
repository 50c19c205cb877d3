"""Lint: flake8 at 99 columns, single quotes, pep257 docstrings (settings in setup.cfg)."""

import os
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_flake8_clean():
    result = subprocess.run([sys.executable, '-m', 'flake8'], cwd=ROOT,
                            capture_output=True, text=True)
    assert result.returncode == 0, 'flake8 found problems:\n' + result.stdout + result.stderr
