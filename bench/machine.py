"""The line every bench prints first: the script, the date and the machine it ran on."""

from __future__ import annotations

import datetime
import os
from pathlib import Path
import platform


def machine_line(script: str, detail: str = '') -> str:
    """
    Return '# bench/NAME  date  host  processor  N cores' and detail after it.

    :param script: the bench's __file__ (or its file name).
    :param detail: appended as it is (start it with its separator).
    """
    return (f'# bench/{Path(script).name}  {datetime.date.today()}  {platform.node()}  '
            f'{platform.processor() or platform.machine()}  {os.cpu_count()} cores{detail}')
