"""Running mbpoll, the independent Modbus client (Debian package), from tests."""

from __future__ import annotations

import re
import shutil
import subprocess

import pytest

UNIT = 1
mbpoll_missing = pytest.mark.skipif(shutil.which("mbpoll") is None, reason="mbpoll (Debian package) not installed")


def mbpoll(port: int, *options: str, write: tuple[int, ...] = (), unit: int = UNIT) -> tuple[int, str, dict[int, int]]:
    """Run mbpoll once against 127.0.0.1:port; (exit status, all output, {reference: value})."""
    argv = ["mbpoll", "-m", "tcp", "-a", str(unit), "-0", "-1", "-o", "5", "-p", str(port), *options, "127.0.0.1"]
    if write:
        argv += ["--", *map(str, write)]
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=60)
    values = {int(m[1]): int(m[2]) for m in re.finditer(r"^\[(\d+)\]:\s+(-?\d+)", proc.stdout, re.MULTILINE)}
    return proc.returncode, proc.stdout + proc.stderr, values
