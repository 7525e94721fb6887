"""The README's main job exactly as its set-up line writes it, from an empty directory, with no
override: it must complete, and its final val/mpjpe_mm must be within 10% of the figure the
README prints for it. Run by .ci/run after the test suite."""

from __future__ import annotations

import json
import shlex
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))
from readme_commands import main_job, main_job_figure

TOLERANCE = 0.10


def main() -> int:
    command = main_job()
    expected, steps = main_job_figure()
    cwd = Path(tempfile.mkdtemp(prefix="main-job-"))
    argv = shlex.split(command)
    argv[0] = str(Path(sys.executable).parent / argv[0])
    start = time.perf_counter()
    done = subprocess.run(argv, cwd=cwd, stdin=subprocess.DEVNULL, timeout=3600)
    minutes = (time.perf_counter() - start) / 60
    runs = list(cwd.glob("outputs/*/*/metrics.json"))
    if done.returncode != 0 or len(runs) != 1:
        print(f"main job `{command}` failed: exit {done.returncode}, {len(runs)} metrics.json under {cwd}")
        return 1
    metrics = json.loads(runs[0].read_text())
    got = metrics.get("val/mpjpe_mm")
    ok = (
        metrics.get("status") == "completed"
        and metrics.get("step") == steps
        and isinstance(got, float)
        and abs(got - expected) <= TOLERANCE * expected
    )
    print(
        f"main job `{command}` from an empty directory: {metrics.get('status')} in {minutes:.1f} min at step "
        f"{metrics.get('step')}, val/mpjpe_mm {got} (README: {expected} at step {steps}, tolerance 10%): "
        + ("OK" if ok else "FAILED")
    )
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
