"""Shared fixtures and markers."""

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CONFIG_DIR = ROOT / 'config'


def pytest_configure(config):
    """Register ament's lint markers."""
    for marker in ('flake8', 'linter', 'pep257'):
        config.addinivalue_line('markers', f'{marker}: lint test')


@pytest.fixture
def config_files():
    """Every parameter file shipped in config/."""
    files = sorted(CONFIG_DIR.glob('*.yaml'))
    assert len(files) == 4
    return files
