"""benchmarks/gpu_check.py, the one-GPU check, on the CPU: its documented smoke run goes through
every code path (bare steps eager and compiled, three Lightning fits, the two quality runs of the
real command) and leaves gpu_check.json; without a GPU the real check says so and exits 2."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
import torch

SCRIPT = Path(__file__).resolve().parent.parent / "benchmarks" / "gpu_check.py"
SMOKE = ["--device", "cpu", "--steps", "2", "--batch", "4", "--bench-steps", "2", "--warmup", "1",
         "--motions", "64", "--workers", "0", "--sync-steps", "2", "--compile-backend", "eager"]  # fmt: skip


def test_the_smoke_run_passes_through_every_stage_and_writes_its_summary(tmp_path):
    proc = subprocess.run(
        [sys.executable, str(SCRIPT), *SMOKE, "--out", str(tmp_path / "check")],
        cwd=tmp_path, capture_output=True, text=True, timeout=900,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    assert "PASS: bf16-mixed val/mpjpe_mm vs fp32" in proc.stdout
    summary = json.loads((tmp_path / "check" / "gpu_check.json").read_text())
    assert summary["verdict"] == "PASS"
    assert [(b["precision"], b["compile"]) for b in summary["bare_step"]] == [
        ("32-true", "off"), ("bf16-mixed", "off"), ("32-true", "eager"), ("bf16-mixed", "eager"),
    ]  # fmt: skip
    assert [(t["precision"], t["compile"]) for t in summary["throughput"]] == [
        ("bf16-mixed", "off"), ("32-true", "off"), ("bf16-mixed", "eager"),
    ]  # fmt: skip
    assert all(t["steps_per_s"] > 0 for t in summary["throughput"])
    assert [q["status"] for q in summary["quality"]] == ["completed", "completed"]
    for q in summary["quality"]:  # the real command's runs, each with its own metrics and log
        run = tmp_path / "check" / f"quality_{q['precision']}"
        assert (run / "metrics.json").is_file() and (run / "gpu_check.log").is_file()
    lines = proc.stdout.splitlines()
    first_bare = next(i for i, line in enumerate(lines) if line.startswith("bare step    32-true"))
    first_quality = next(i for i, line in enumerate(lines) if line.startswith("quality      32-true"))
    assert first_bare < first_quality  # each line as measured, the cheap stages first
    assert "verdict of the eager checks: PASS so far (the compiled lines next)" in proc.stdout


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a GPU")
def test_without_a_gpu_the_check_says_so_and_exits_2(tmp_path):
    proc = subprocess.run(
        [sys.executable, str(SCRIPT)], cwd=tmp_path, capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 2
    assert "no CUDA device" in proc.stderr and "--device cpu" in proc.stderr
