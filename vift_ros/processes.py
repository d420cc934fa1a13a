"""Child processes for the demo, the bench and the tests: console scripts of this environment, each run in a DDS
domain of its own.

``claim_domain`` hands out ROS_DOMAIN_IDs machine-wide: an exclusive ``flock`` on one lock file per domain in a
shared folder, held while the claim lives, so concurrent runs (tests, demo, bench, two pytest sessions, other users)
never share a domain. Fast DDS listens on 7400 + 250 * domain (+ small offsets): domains above 101 fall in the Linux
ephemeral port range, where any outgoing connection can take the port first; domain 0 is the ROS default that other
ROS software on the machine uses. So domains 1-101 only.
"""
from __future__ import annotations

import fcntl
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Mapping
from pathlib import Path
from types import TracebackType

DOMAINS = range(1, 102)
DOMAIN_LOCK_DIR = Path(tempfile.gettempdir()) / 'vift_ros-domain-locks'
PACKAGE = 'vift_ros'


class DomainClaim:
    """An exclusive claim on ``domain``; released by :meth:`release`, at the end of a ``with`` block, or at exit."""

    def __init__(self, domain: int, fd: int) -> None:
        self.domain = domain
        self._fd: int | None = fd

    def release(self) -> None:
        """Give the domain back (closing the lock file drops the lock); idempotent."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> DomainClaim:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 traceback: TracebackType | None) -> None:
        self.release()

    def __repr__(self) -> str:
        return f'DomainClaim(domain={self.domain}, held={self._fd is not None})'


def claim_domain(lock_dir: Path = DOMAIN_LOCK_DIR) -> DomainClaim:
    """Claim a ROS domain in ``DOMAINS`` that no other live claim (any process, any user) holds, trying them in a
    random order. RuntimeError when every one is held."""
    try:
        lock_dir.mkdir(parents=True)
        os.chmod(lock_dir, 0o1777)  # shared by every user's runs, sticky like /tmp
    except FileExistsError:
        pass
    held, unopened = 0, None
    for domain in random.Random().sample(DOMAINS, len(DOMAINS)):
        try:  # read-only is enough for flock, and works on a lock file another user created
            fd = os.open(lock_dir / f'{domain}.lock', os.O_RDONLY | os.O_CREAT | os.O_NOFOLLOW | os.O_CLOEXEC, 0o666)
        except OSError as err:  # e.g. a folder we may not write to, or a symlink planted there: not claimable
            unopened = err
            continue
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            held += 1
            continue
        return DomainClaim(domain, fd)
    detail = f', {len(DOMAINS) - held} cannot be opened ({unopened})' if unopened else ''
    raise RuntimeError(f'no free ROS domain in {DOMAINS[0]}-{DOMAINS[-1]}: {held} claimed by other runs on this '
                       f'machine{detail} (lock files in {lock_dir})')


def isolated_ros_env(domain: int, base: Mapping[str, str] | None = None) -> dict[str, str]:
    """``base`` (default: this process's environment) on its own ROS_DOMAIN_ID with localhost-only discovery."""
    env = {**(os.environ if base is None else base), 'ROS_DOMAIN_ID': str(domain),
           'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST', 'RMW_IMPLEMENTATION': 'rmw_fastrtps_cpp'}
    env.pop('ROS_LOCALHOST_ONLY', None)
    return env


def console_script(name: str) -> str:
    """Path of the executable ``name``: next to this interpreter (a venv), else on PATH, else in the package's ament
    prefix, ``lib/vift_ros`` (where ``colcon build`` installs the console scripts). FileNotFoundError naming where it
    looked."""
    beside = Path(sys.executable).parent / name
    if beside.is_file() and os.access(beside, os.X_OK):
        return str(beside)
    on_path = shutil.which(name)
    if on_path is not None:
        return on_path
    looked = [str(beside.parent), 'PATH']
    try:
        from ament_index_python.packages import PackageNotFoundError, get_package_prefix
    except ImportError:
        looked.append('the ament index (ament_index_python is not installed)')
    else:
        try:
            installed = Path(get_package_prefix(PACKAGE)) / 'lib' / PACKAGE / name
        except PackageNotFoundError:
            looked.append(f'the ament index (no {PACKAGE} on AMENT_PREFIX_PATH)')
        else:
            if installed.is_file() and os.access(installed, os.X_OK):
                return str(installed)
            looked.append(str(installed.parent))
    raise FileNotFoundError(f'{name} not found in {", ".join(looked)}: run `make setup`, or `colcon build` and source '
                            f'install/setup.bash')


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


FASTDDS_PROFILE = Path(__file__).with_name('fastdds.xml')  # also installed as share/vift_ros/config/fastdds.xml


def dds_profile_env(env: Mapping[str, str]) -> dict[str, str]:
    """``env`` (an ``isolated_ros_env``) with the package's Fast DDS profile (:data:`FASTDDS_PROFILE`): shared memory
    large enough for camera images, so best-effort images are not lost in UDP fragments, and a 0.1 s writer heartbeat,
    so a reliable sample lost right after discovery is repaired at once (the default 3 s stalls a lockstep replay).
    The demo and the bench run with it; the tests keep Fast DDS's defaults."""
    return {**env, 'FASTRTPS_DEFAULT_PROFILES_FILE': str(FASTDDS_PROFILE),
            'FASTDDS_DEFAULT_PROFILES_FILE': str(FASTDDS_PROFILE)}
