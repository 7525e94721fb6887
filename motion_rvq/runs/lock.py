"""One job per run directory: the lock a run takes on its directory before it writes there.

`RUN_LOCK` (`run.lock` in the run directory) names its holder: host, PID, since when, the
command. Each holder first writes that record to a file of its own (`.run.lock.<token>`) and
then hard-links it to `run.lock`, which fails when the lock exists (atomic, also on NFS); where
the file system has no hard links, `run.lock` is created with O_CREAT|O_EXCL instead.

A lock left by a job that is gone is taken over:
- on this machine (same host name, boot and PID namespace), when its PID no longer exists or
  belongs to a process started at another time (`/proc/<pid>/stat`);
- from another machine, when its heartbeat is older than `STALE_AFTER_S`: the holder touches
  its own file every `HEARTBEAT_S` seconds from a daemon thread.
Taking over renames the dead holder's own file away first. Only one process can do that
rename, and only that one removes `run.lock`; it then links its own file as any newcomer
does. So of several newcomers at most one wins, whether the lock they met was live or dead.

The lock is held by the process that runs the job (under DDP the launching rank: the ranks it
starts, and those of other nodes, take none) and released when the job ends; a killed holder
leaves it behind for the next run to take over.
"""

from __future__ import annotations

import json
import os
import re
import secrets
import socket
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path

RUN_LOCK = "run.lock"
HEARTBEAT_S = 30.0
STALE_AFTER_S = 300.0  # another machine's lock without a heartbeat for this long is a dead job's
TAKEOVER_WAIT_S = 2.0  # how long to wait for another process that is taking over a dead lock


class RunDirLocked(RuntimeError):
    """The run directory is another live job's: nothing there may be touched."""


def _read(path: str) -> str | None:
    try:
        return Path(path).read_text().strip()
    except OSError:
        return None


def machine() -> str:
    """This machine as a PID means the same thing on it: the boot and the PID namespace
    ("" where /proc does not say)."""
    boot = _read("/proc/sys/kernel/random/boot_id") or ""
    try:
        namespace = os.readlink("/proc/self/ns/pid")
    except OSError:
        namespace = ""
    return f"{boot} {namespace}".strip()


def _proc_stat(pid: int) -> list[str]:
    """The fields of /proc/<pid>/stat from the third on (state, ..., starttime at [19]); []
    where /proc does not say."""
    stat = _read(f"/proc/{pid}/stat")
    return stat.rsplit(")", 1)[-1].split() if stat else []  # after the name, which may hold spaces


def process_start(pid: int) -> str | None:
    """When process `pid` started (clock ticks since boot, /proc/<pid>/stat field 22); None
    where /proc does not say or the process does not exist."""
    fields = _proc_stat(pid)
    return fields[19] if len(fields) > 19 else None


def pid_exists(pid: int) -> bool:
    """True while process `pid` runs (a killed one that its parent has not reaped yet, a
    zombie, does not)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        pass
    fields = _proc_stat(pid)
    return not fields or fields[0] not in ("Z", "X")


def _command() -> str:
    words = [Path(sys.argv[0]).name, *sys.argv[1:]] if sys.argv and sys.argv[0] else []
    text = " ".join(words)
    return text if len(text) <= 300 else text[:297] + "..."


@dataclass(frozen=True)
class Holder:
    """Who holds a run directory's lock: the record in its lock file."""

    host: str
    pid: int
    since: float  # time.time() when the lock was taken
    command: str
    token: str  # names the holder's own file, .run.lock.<token>
    machine: str = ""  # `machine()` of the holder's host
    started: str | None = None  # `process_start(pid)` of the holder

    @classmethod
    def of_this_process(cls) -> Holder:
        pid = os.getpid()
        return cls(
            host=socket.gethostname(),
            pid=pid,
            since=time.time(),
            command=_command(),
            token=f"{pid}-{secrets.token_hex(6)}",
            machine=machine(),
            started=process_start(pid),
        )

    def describe(self) -> str:
        since = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(self.since))
        command = f" ({self.command})" if self.command else ""
        return f"PID {self.pid} on {self.host} since {since}{command}"

    def on_this_machine(self) -> bool:
        return self.host == socket.gethostname() and self.machine == machine()

    def why_gone(self, heartbeat_age: float) -> str | None:
        """Why this holder is a job that is gone (its lock may be taken over); None while it
        may still be running."""
        if self.on_this_machine():
            if not pid_exists(self.pid):
                return "its process is gone"
            now = process_start(self.pid)
            if self.started is not None and now is not None and now != self.started:
                return "its PID now belongs to another process"
            return None
        if heartbeat_age > STALE_AFTER_S:
            return f"no heartbeat for {heartbeat_age:.0f} s (more than {STALE_AFTER_S:.0f} s)"
        return None


def own_file(lock_path: Path, token: str) -> Path:
    """The holder's own file beside the lock, which its heartbeat touches."""
    if not re.fullmatch(r"[A-Za-z0-9_-]+", token):
        raise ValueError(f"{lock_path}: bad holder token {token!r}")
    return lock_path.with_name(f".{lock_path.name}.{token}")


def read_holder(lock_path: Path) -> Holder | None:
    """The holder that `lock_path` names; None when there is no lock (or it is being written)."""
    try:
        text = lock_path.read_text()
    except FileNotFoundError:
        return None
    if not text.strip():
        return None  # created with O_EXCL, its record not written yet
    try:
        record = json.loads(text)
        return Holder(**{**record, "pid": int(record["pid"]), "since": float(record["since"])})
    except (ValueError, TypeError, KeyError):
        raise RunDirLocked(
            f"{lock_path} is not a run lock motion-rvq can read; if no job is running in "
            f"{lock_path.parent}, remove it"
        ) from None


def heartbeat_age(lock_path: Path, holder: Holder) -> float | None:
    """Seconds since `holder` last touched its own file; None when that file is gone (the
    holder is releasing the lock, or another process is taking it over)."""
    try:
        return time.time() - own_file(lock_path, holder.token).stat().st_mtime
    except FileNotFoundError:
        return None


class RunLock:
    """The lock on one run directory: `take()` it before writing there, `release()` it at the
    end (or use it as a context manager)."""

    def __init__(self, run_dir: str | os.PathLike) -> None:
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / RUN_LOCK
        self.holder = Holder.of_this_process()
        self.own = own_file(self.path, self.holder.token)
        self._stop = threading.Event()
        self._held = False

    def take(self) -> Holder | None:
        """Take the lock; returns the dead job it was taken over from (None if it was free).
        RunDirLocked, naming the holder and the lock file, while another job holds it."""
        self.run_dir.mkdir(parents=True, exist_ok=True)
        record = (json.dumps(asdict(self.holder), indent=1) + "\n").encode()
        fd = os.open(self.own, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        with os.fdopen(fd, "wb") as f:
            f.write(record)
            f.flush()
            os.fsync(f.fileno())
        taken_over = None
        deadline = time.monotonic() + TAKEOVER_WAIT_S
        try:
            while not self._publish(record):
                holder = read_holder(self.path)
                age = heartbeat_age(self.path, holder) if holder is not None else None
                if holder is not None and age is not None:
                    if holder.why_gone(age) is None:
                        raise RunDirLocked(self._refusal(holder, age))
                    if self._claim(holder):
                        taken_over = holder
                        continue
                if time.monotonic() > deadline:  # a newcomer or a takeover killed half-way
                    who = f" from {holder.describe()}" if holder is not None else ""
                    raise RunDirLocked(
                        f"{self.run_dir} is being taken over{who} by another process; if no job is "
                        f"running there, remove {self.path}"
                    )
                time.sleep(0.05)
        except BaseException:
            self.own.unlink(missing_ok=True)
            raise
        self._held = True
        threading.Thread(target=self._beat, name="run-lock-heartbeat", daemon=True).start()
        return taken_over

    def _publish(self, record: bytes) -> bool:
        """Make `run.lock` this holder's, if there is none; False when one exists."""
        try:
            os.link(self.own, self.path)
            return True
        except FileExistsError:
            return False
        except OSError:  # no hard links here
            pass
        try:
            fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            return False
        with os.fdopen(fd, "wb") as f:
            f.write(record)
            f.flush()
            os.fsync(f.fileno())
        return True

    def _claim(self, dead: Holder) -> bool:
        """Remove the lock of `dead`, if this process is the one that claims it (renames the
        dead holder's own file away); False when another process got there first."""
        claimed = self.own.with_name(f"{self.own.name}.claimed")
        try:
            os.rename(own_file(self.path, dead.token), claimed)
        except FileNotFoundError:
            return False
        self.path.unlink(missing_ok=True)  # only the claimer removes it: it is still the dead one's
        claimed.unlink(missing_ok=True)
        return True

    def _refusal(self, holder: Holder, age: float) -> str:
        heartbeat = (
            f"; its last heartbeat was {age:.0f} s ago (taken over after {STALE_AFTER_S:.0f} s without one)"
        )
        return (
            f"{self.run_dir} is in use by another run: {holder.describe()}"
            f"{'' if holder.on_this_machine() else heartbeat}; lock file {self.path}. Wait for it to end, "
            "or give this run another directory (hydra.run.dir=..., with -m hydra.sweep.dir=...)"
        )

    def _beat(self) -> None:
        while not self._stop.wait(HEARTBEAT_S):
            try:
                os.utime(self.own)
            except FileNotFoundError:
                print(
                    f"warning: another process took over {self.path} (this job was thought dead); "
                    "two jobs may now write in its directory",
                    file=sys.stderr,
                )
                return
            except OSError:
                continue

    def release(self) -> None:
        """Give the lock back (if this process still holds it)."""
        if not self._held:
            return
        self._held = False
        self._stop.set()
        if self.own.exists():  # not claimed by another process since
            holder = None
            try:
                holder = read_holder(self.path)
            except RunDirLocked:
                pass
            if holder is not None and holder.token == self.holder.token:
                self.path.unlink(missing_ok=True)
            self.own.unlink(missing_ok=True)

    def __enter__(self) -> RunLock:
        self.take()
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


@contextmanager
def holding(path: Path, command: str, who: str = "a job", speaker: str | None = None) -> Iterator[None]:
    """While the block runs, this process holds `path`'s RunLock. Held by a live process
    already, or not writable: one line on stderr naming it (`command`: the program's name), exit
    code 1. A lock left by a process that is gone is taken over, saying so in one line:
    "<speaker>: took over <lock> from <who> that is gone: <holder>" (speaker: `command`)."""
    lock = RunLock(path)
    try:
        dead = lock.take()
    except RunDirLocked as e:
        print(f"{command}: {e}", file=sys.stderr)
        sys.exit(1)
    except OSError as e:
        print(f"{command} failed: cannot write the lock {lock.path}: {e.strerror or e}", file=sys.stderr)
        sys.exit(1)
    if dead is not None:
        print(f"{speaker or command}: took over {lock.path} from {who} that is gone: {dead.describe()}")
    try:
        yield
    finally:
        lock.release()
