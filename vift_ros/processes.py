"""Child processes for the demo and the tests: console scripts of this environment in an isolated DDS domain."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from collections.abc import Mapping
from pathlib import Path

BIN = Path(sys.executable).parent


def isolated_ros_env(domain: int, base: Mapping[str, str] | None = None) -> dict[str, str]:
    """``base`` (default: this process's environment) on its own ROS_DOMAIN_ID with localhost-only discovery."""
    env = {**(os.environ if base is None else base), 'ROS_DOMAIN_ID': str(domain),
           'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST', 'RMW_IMPLEMENTATION': 'rmw_fastrtps_cpp'}
    env.pop('ROS_LOCALHOST_ONLY', None)
    return env


def console_script(name: str) -> str:
    """Path of one of the package's console scripts next to this interpreter."""
    path = BIN / name
    if not path.exists():
        raise FileNotFoundError(f'{path} not found: run `make setup` (the package installs its console scripts)')
    return str(path)


def start_logged(args: list[str], log: Path, env: Mapping[str, str] | None = None) -> subprocess.Popen:
    """Start ``args`` unbuffered with stdout and stderr into ``log``."""
    env = {**(os.environ if env is None else env), 'PYTHONUNBUFFERED': '1', 'RCUTILS_LOGGING_BUFFERED_STREAM': '0'}
    with open(log, 'wb') as handle:
        return subprocess.Popen(args, stdout=handle, stderr=subprocess.STDOUT, env=env)


def wait_for_log(log: Path, text: str, proc: subprocess.Popen, timeout: float = 60.0) -> str:
    """Wait until ``text`` appears in ``log``; returns the log. RuntimeError if ``proc`` exits or time runs out."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        content = log.read_text(errors='replace') if log.exists() else ''
        if text in content:
            return content
        if proc.poll() is not None:
            raise RuntimeError(f'{Path(proc.args[0]).name} exited with {proc.returncode} before logging {text!r}; '
                               f'{log}:\n{content[-2000:]}')
        time.sleep(0.1)
    raise RuntimeError(f'{text!r} not logged by {Path(proc.args[0]).name} within {timeout:.0f} s; {log}:\n'
                       + log.read_text(errors='replace')[-2000:])


def stop(proc: subprocess.Popen, timeout: float = 20.0) -> int:
    """SIGINT (a clean ROS shutdown), then SIGKILL after ``timeout``; returns the exit code."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode
