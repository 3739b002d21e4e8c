"""Shared fixtures and markers."""

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CONFIG_DIR = ROOT / 'config'


def pytest_configure(config):
    """Register ament's lint markers; refuse to run where DDS could leave the machine."""
    for marker in ('flake8', 'linter', 'pep257'):
        config.addinivalue_line('markers', f'{marker}: lint test')
    # /proc/net/dev lists the interfaces of this process's network namespace.
    lines = Path('/proc/net/dev').read_text().splitlines()[2:]
    interfaces = {line.split(':')[0].strip() for line in lines} - {'lo'}
    if interfaces:
        msg = (f'network interfaces {sorted(interfaces)} are visible: the rclpy tests must run '
               'in a loopback-only namespace; use `make test` or tools/isolated.sh')
        raise pytest.UsageError(msg)


@pytest.fixture
def config_files():
    """Every parameter file shipped in config/."""
    files = sorted(CONFIG_DIR.glob('*.yaml'))
    assert len(files) == 4
    return files
