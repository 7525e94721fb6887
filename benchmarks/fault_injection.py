"""Fault injection against the real `motion-rvq-train`: kills, SIGTERM, bad checkpoints, bad
configs and malformed motion files; prints the figures of the README's "Faults" section.

1. SIGKILL at random moments (during a training step, a validation, a checkpoint write: the
   moment after the file is written and before it is renamed to its final name), each run
   killed `--kills-per-run` times and resumed with `motion-rvq-train resume=<run dir>` each
   time. Every run must end with the uninterrupted run's final weights, bitwise; no file under
   a final name may be partial at any kill; the steps lost per kill (steps done when killed
   minus the step resumed from) may not exceed the checkpoint interval.
2. SIGTERM mid-run: exit code 0, a checkpoint at the step it stopped (nothing lost), metrics.json
   says "interrupted"; resumed, the run ends bitwise as the uninterrupted one.
3. Bad checkpoints given to ckpt_path= / resume=: truncated, corrupted, another config, one that
   needs pickle; a corrupted last.ckpt with resume_fallback=true resumes from previous.ckpt.
4. Bad configs: each must exit non-zero before training starts, with one line naming the key
   and the value.
5. Malformed .npy motion files (random mutations of valid ones): each must be read or rejected
   with an error naming the file.

A "crash without a clear message" is any bad input that is accepted silently, or rejected with
a traceback, several lines, or a message that does not name the file / key.

    python benchmarks/fault_injection.py [--kills 10] [--kills-per-run 2] [--seed 0] [--json out.json]

The runs use the tiny model on the synthetic data (seconds per run), so the figures measure the
recovery logic, not the seed model's speed.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from motion_rvq.training.checkpoints import last_checkpoint

HERE = Path(__file__).resolve().parent
STEPS = 60
EVERY = 10  # checkpoint interval of these runs: the most steps a kill may cost
RUN = [
    "data=synthetic",
    "model.latent_dim=32",
    "model.hidden_dim=64",
    "model.num_embeddings=32",
    "data.batch_size=16",
    "callbacks.progress_bar=none",
    "callbacks.num_render_motions=1",
    "trainer.enable_model_summary=false",
    f"trainer.max_steps={STEPS}",
    "trainer.val_check_interval=15",
    f"callbacks.checkpoint.every_n_train_steps={EVERY}",
    "seed=7",
]
PROBE = "callbacks.extra=[{_target_:fault_probe.FaultProbe}]"
PHASES = ("step", "validation", "checkpoint write")


def train_command() -> list[str]:
    here = Path(sys.executable).with_name("motion-rvq-train")
    return [str(here)] if here.exists() else [sys.executable, "-m", "motion_rvq.train"]


def train(*overrides: str, env: dict[str, str] | None = None, check: bool = False, timeout: int = 300):
    """motion-rvq-train with `overrides`, to the end: the finished process (text output kept)."""
    return subprocess.run(
        [*train_command(), *overrides], env=env or child_env(), check=check, capture_output=True, text=True,
        timeout=timeout,
    )  # fmt: skip


HOLDS = {"validation": ("0.15", "0"), "checkpoint write": ("0", "0.3")}  # (validation batch, file write) s


def child_env(probe_log: Path | None = None, phase: str | None = None) -> dict[str, str]:
    """The runs' environment; with `probe_log`, probed, holding the moments that a kill of
    `phase` aims at (HOLDS: each validation batch, or each file between its write and its
    rename) and nothing else (no phase: no hold)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(HERE), env.get("PYTHONPATH", "")]).rstrip(os.pathsep)
    env.pop("MOTION_RVQ_DDP_JOB", None)
    if probe_log is not None:
        val_hold, write_hold = HOLDS.get(phase or "", ("0", "0"))
        env.update(FAULT_PROBE_LOG=str(probe_log), FAULT_PROBE_VAL_HOLD=val_hold)
        env.update(FAULT_PROBE_WRITE_HOLD=write_hold)
    return env


def state(path: Path) -> tuple[int, dict[str, torch.Tensor]]:
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    return int(ckpt["global_step"]), ckpt["state_dict"]


def bitwise_equal(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def whole_files(run_dir: Path) -> list[str]:
    """Files under final names that are not whole: checkpoints that do not load, JSON/YAML
    that does not parse. Empty when all are whole."""
    bad = []
    for path in (
        sorted((run_dir / "checkpoints").glob("*.ckpt")) if (run_dir / "checkpoints").is_dir() else []
    ):
        try:
            state(path)
        except Exception as e:  # any failure means a partial file
            bad.append(f"{path.name}: {type(e).__name__}")
    for path in (run_dir / "metrics.json",):
        if path.exists():
            try:
                json.loads(path.read_text())
            except ValueError:
                bad.append(path.name)
    return bad


def parse_events(lines) -> list[tuple[str, str]]:
    """(event, value) of each probe log line (`event value [time]`); others are skipped."""
    return [(parts[0], parts[1]) for parts in (line.split() for line in lines) if len(parts) >= 2]


def probe_events(log: Path) -> list[tuple[str, str]]:
    """Every event of the probe log so far (the last line too, ended or not)."""
    return parse_events(log.read_text().splitlines()) if log.exists() else []


class ProbeTail:
    """The probe log's events so far, read as it grows: each poll reads only the bytes appended
    since the last one (a whole line at a time), so that polling every 2 ms takes next to no
    CPU from the run it watches."""

    def __init__(self, log: Path) -> None:
        self.log, self.offset, self.rest = log, 0, b""
        self.events: list[tuple[str, str]] = []

    def poll(self) -> bool:
        """Read what was appended; True if it held new events."""
        try:
            if self.log.stat().st_size <= self.offset:
                return False
            with open(self.log, "rb") as f:
                f.seek(self.offset)
                chunk = f.read()
        except FileNotFoundError:
            return False
        self.offset += len(chunk)
        *lines, self.rest = (self.rest + chunk).split(b"\n")
        new = parse_events(line.decode() for line in lines)
        self.events.extend(new)
        return bool(new)


@dataclass
class Kill:
    phase: str
    killed_at_step: int  # steps completed when killed
    resumed_from: int  # the step of the checkpoint the resume started from
    partial_files: list[str]
    landed: bool  # the kill hit the phase it aimed at

    @property
    def lost(self) -> int:
        return self.killed_at_step - self.resumed_from


@dataclass
class RunResult:
    kills: list[Kill] = field(default_factory=list)
    recovered: bool = False
    detail: str = ""


def wait_for(tail: ProbeTail, proc: subprocess.Popen, want, timeout: float = 300.0) -> bool:
    """Poll the probe log (every 2 ms) until `want(events)` is true; False if the run ended
    first. `want` sees every event so far, and is asked again only when new ones came."""
    start = time.monotonic()
    tail.poll()
    if want(tail.events):
        return True
    while time.monotonic() - start < timeout:
        if tail.poll() and want(tail.events):
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.002)
    return False


def steps_done(events: list[tuple[str, str]]) -> int:
    ends = [int(v) for e, v in events if e == "step_end"]
    return max(ends) if ends else 0


USED: set[tuple[str, int]] = set()


def fresh_target(phase: str, options: list[int], rng: random.Random) -> int:
    """A random step for the kill, preferring one that no earlier kill of this phase used."""
    unused = [o for o in options if (phase, o) not in USED] or options
    target = rng.choice(unused)
    USED.add((phase, target))
    return target


def kill_once(
    cmd: list[str], run_dir: Path, log: Path, phase: str, rng: random.Random, step_time: float
) -> Kill | None:
    """Start (or resume) the run, SIGKILL it at a random moment of `phase`; None if the run
    finished before the moment came."""
    log.unlink(missing_ok=True)
    tail = ProbeTail(log)
    env = child_env(log, phase)
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        if not wait_for(tail, proc, lambda ev: any(e == "step_start" for e, _ in ev)):
            return None
        events0 = tail.events
        first = int(next(v for e, v in events0 if e == "step_start"))
        remaining = STEPS - first
        if phase == "step":
            target = fresh_target(phase, list(range(first, first + max(remaining - 1, 1))), rng)
            ok = wait_for(tail, proc, lambda ev: ("step_start", str(target)) in ev)
            time.sleep(rng.uniform(0.0, 0.8 * step_time))  # within the step: data, forward, backward, update
        elif phase == "validation":
            vals = [s for s in range(first + 1, STEPS) if s % 15 == 0]
            if not vals:
                return None
            target = fresh_target(phase, vals, rng)
            ok = wait_for(tail, proc, lambda ev: ("val_batch", str(target)) in ev)
            time.sleep(rng.uniform(0.0, 0.1))  # inside the held validation batch
        else:
            writes = [s for s in range(first + 1, STEPS) if s % EVERY == 0]
            if not writes:
                return None
            target = fresh_target(phase, writes, rng)
            ok = wait_for(
                tail,
                proc,
                lambda ev: (
                    steps_done(ev) >= target - 1
                    and any(e == "write" and v.endswith(".tmp") and "ckpt" in v for e, v in ev[-3:])
                ),
            )
            time.sleep(rng.uniform(0.0, 0.2))  # between the write and the rename
        if not ok:
            return None
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        events = probe_events(log)
        last = events[-1][0] if events else ""
        landed = {
            "step": last == "step_start",
            "validation": last == "val_batch",
            "checkpoint write": last == "write",
        }[phase]
        last_ckpt = last_checkpoint(run_dir)
        resumed_from = state(last_ckpt)[0] if last_ckpt.is_file() else 0
        return Kill(phase, steps_done(events), resumed_from, whole_files(run_dir), landed)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def kill_and_resume_run(
    root: Path, index: int, phases: list[str], rng: random.Random, reference, step_time: float
) -> RunResult:
    run_dir = root / f"killed-{index}"
    log = root / f"probe-{index}.log"
    result = RunResult()
    fresh = [*train_command(), *RUN, PROBE, f"hydra.run.dir={run_dir}"]
    resume = [*train_command(), f"resume={run_dir}"]
    for n, phase in enumerate(phases):
        kill = kill_once(fresh if n == 0 else resume, run_dir, log, phase, rng, step_time)
        if kill is None:
            result.detail = f"the run ended before the {phase} kill"
            break
        result.kills.append(kill)
    done = subprocess.run(resume, env=child_env(log), capture_output=True, text=True, timeout=600)  # no hold
    if done.returncode != 0:
        result.detail = f"resume exit {done.returncode}: {done.stderr.strip().splitlines()[-1:]}"
        return result
    step, weights = state(last_checkpoint(run_dir))
    status = json.loads((run_dir / "metrics.json").read_text()).get("status")
    result.recovered = step == reference[0] and bitwise_equal(weights, reference[1]) and status == "completed"
    if not result.recovered:
        result.detail = (
            f"final step {step}, status {status}, bitwise equal {bitwise_equal(weights, reference[1])}"
        )
    return result


def reference_run(root: Path) -> tuple[tuple[int, dict], float]:
    run_dir, log = root / "reference", root / "probe-reference.log"
    env = child_env(log)  # no hold
    train(*RUN, PROBE, f"hydra.run.dir={run_dir}", env=env, check=True, timeout=600)
    lines = [line.split() for line in log.read_text().splitlines()]
    starts = {int(v): float(t) for e, v, t in lines if e == "step_start"}
    ends = {int(v) - 1: float(t) for e, v, t in lines if e == "step_end"}
    durations = sorted(ends[s] - starts[s] for s in starts if s in ends)
    return state(last_checkpoint(run_dir)), durations[len(durations) // 2]


def sigterm_run(root: Path, reference, rng: random.Random) -> dict:
    run_dir, log = root / "sigterm", root / "probe-sigterm.log"
    cmd = [*train_command(), *RUN, PROBE, f"hydra.run.dir={run_dir}"]
    env = child_env(log)  # no hold
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    target = rng.randrange(5, STEPS - 10)
    wait_for(ProbeTail(log), proc, lambda ev: steps_done(ev) >= target)
    sent = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    took = time.monotonic() - sent
    done_at = steps_done(probe_events(log))
    ckpt_step = state(last_checkpoint(run_dir))[0]
    status = json.loads((run_dir / "metrics.json").read_text()).get("status")
    lines = [ln for ln in err.strip().splitlines() if ln.strip() and not ln.startswith("[")]
    resumed = train(f"resume={run_dir}", env=env, timeout=600)
    step, weights = state(last_checkpoint(run_dir))
    return {
        "exit_code": proc.returncode,
        "seconds_to_exit": round(took, 2),
        "steps_done": done_at,
        "checkpoint_step": ckpt_step,
        "status": status,
        "message": lines[-1] if lines else "",
        "resumed_bitwise": resumed.returncode == 0
        and step == reference[0]
        and bitwise_equal(weights, reference[1]),
        # the step running at SIGTERM completes and is saved: nothing done is lost
        "steps_lost": max(done_at - ckpt_step, 0),
        "ok": proc.returncode == 0 and ckpt_step >= done_at and status == "interrupted",
    }


def one_line_error(proc: subprocess.CompletedProcess, *needles: str) -> tuple[bool, str]:
    """Rejected with one clear line: non-zero exit, no traceback, the last stderr line names
    every needle."""
    lines = [ln for ln in proc.stderr.strip().splitlines() if ln.strip() and not ln.startswith("[")]
    last = lines[-1] if lines else ""
    clear = proc.returncode != 0 and "Traceback" not in proc.stderr and all(n in last for n in needles)
    return clear, last


BAD_CONFIGS = [  # (override, what the message must name)
    ("model.num_quantizers=0", ("model.num_quantizers", "0")),
    ("model.num_embeddings=1", ("model.num_embeddings", "1")),
    ("model.latent_dim=-4", ("model.latent_dim", "-4")),
    ("model.hidden_dim=0", ("model.hidden_dim", "0")),
    ("model.num_layers=0", ("model.num_layers", "0")),
    ("model.downsampling_ratio=3", ("model.downsampling_ratio", "3")),
    ("model.decay=1.5", ("model.decay", "1.5")),
    ("model.quantization_dropout=2", ("model.quantization_dropout", "2")),
    ("model.commitment_cost=-1", ("model.commitment_cost", "-1")),
    ("model.dead_code_threshold=-1", ("model.dead_code_threshold", "-1")),
    ("model.input_dim=100", ("model.input_dim", "100")),
    ("data.data_dir=/does/not/exist", ("data.data_dir", "/does/not/exist")),
    ("data.feature_dim=251", ("data.feature_dim", "251")),
    ("model.codebook=512", ("model.codebook", "512")),
    ("+model.codebook=512", ("model.codebook", "512")),
    ("+optimizer.lr=1", ("optimizer", "1")),
    ("data=humanml4d", ("data", "humanml4d")),
    ("optim.lr=0", ("optim.lr", "0")),
    ("trainer.max_steps=many", ("trainer.max_steps", "many")),
    ("data.batch_size=0", ("data.batch_size", "0")),
    ("loss.vel_weight=-2", ("loss.vel_weight", "-2")),
    ("callbacks.progress_bar=fancy", ("callbacks.progress_bar", "fancy")),
]


def bad_configs(root: Path, count: int | None = None) -> list[dict]:
    out = []
    for override, needles in BAD_CONFIGS[:count]:
        run_dir = root / "bad-config" / str(len(out))
        proc = train(*RUN, override, f"hydra.run.dir={run_dir}")
        clear, line = one_line_error(proc, *needles)
        started = (run_dir / "checkpoints").exists() or (run_dir / "tensorboard").exists()
        out.append({"input": override, "clear": clear and not started, "message": line})
    return out


def bad_checkpoints(root: Path, reference_dir: Path) -> list[dict]:
    good = last_checkpoint(reference_dir)
    data = good.read_bytes()
    cases = []
    bad_dir = root / "bad-ckpt"
    bad_dir.mkdir(parents=True, exist_ok=True)
    truncated = bad_dir / "truncated.ckpt"
    truncated.write_bytes(data[: len(data) // 2])
    cases.append(("truncated checkpoint", truncated, ("truncated.ckpt",)))
    corrupted = bad_dir / "corrupted.ckpt"
    noise = bytearray(data)
    rng = np.random.default_rng(0)
    for i in rng.integers(64, len(noise) - 1, 2000):
        noise[i] ^= 0xFF
    corrupted.write_bytes(bytes(noise))
    cases.append(("corrupted checkpoint", corrupted, ("corrupted.ckpt",)))
    pickled = bad_dir / "pickled.ckpt"
    ckpt = torch.load(good, map_location="cpu", weights_only=True)
    ckpt["hyper_parameters"]["extra"] = argparse.Namespace(lr=1)  # an object that only pickle restores
    torch.save(ckpt, pickled)
    cases.append(("checkpoint that needs pickle", pickled, ("pickled.ckpt", "pickle")))
    other_dir = root / "other-config"
    train(*RUN, "model.num_embeddings=64", "trainer.max_steps=2", f"hydra.run.dir={other_dir}", check=True)
    cases.append(
        (
            "checkpoint of another config",
            last_checkpoint(other_dir),
            ("last.ckpt", "model.num_embeddings"),
        )
    )
    out = []
    for name, path, needles in cases:
        proc = train(*RUN, f"ckpt_path={path}", f"hydra.run.dir={root / 'bad-ckpt-run' / str(len(out))}")
        clear, line = one_line_error(proc, *needles)
        out.append({"input": name, "clear": clear, "message": line})
    # resume with a corrupted last.ckpt: refused with a hint; with resume_fallback=true it resumes
    run_dir = root / "fallback"
    train(*RUN, "trainer.max_steps=30", f"hydra.run.dir={run_dir}", check=True)
    last = last_checkpoint(run_dir)
    last.write_bytes(last.read_bytes()[:1000])
    refused = train(f"resume={run_dir}")
    clear, line = one_line_error(refused, "last.ckpt", "resume_fallback")
    out.append({"input": "resume with a corrupted last.ckpt", "clear": clear, "message": line})
    fallback = train(f"resume={run_dir}", "resume_fallback=true")
    step = state(last)[0] if fallback.returncode == 0 else None
    out.append(
        {
            "input": "resume_fallback=true with a corrupted last.ckpt",
            "clear": fallback.returncode == 0 and step == 30,
            "message": f"exit {fallback.returncode}, final step {step}",
        }
    )
    return out


def malformed_motions(root: Path, count: int, seed: int) -> list[dict]:
    """Random mutations of valid motion files, each read by the loader's file check."""
    if count <= 0:
        return []
    from datamodules.npy import check_motion_file

    rng = np.random.default_rng(seed)
    directory = root / "npy"
    directory.mkdir(parents=True, exist_ok=True)
    out = []
    for i in range(count):
        path = directory / f"m{i:04d}.npy"
        kind = ["truncate", "flip_header", "dtype", "object", "shape", "nonfinite", "garbage", "rank"][i % 8]
        array = rng.standard_normal((int(rng.integers(1, 80)), 263)).astype(np.float32)
        if kind == "dtype":
            array = array.astype(rng.choice([np.complex64, np.bool_, np.int8, "U3", "datetime64[s]"]))
        if kind == "rank":
            array = array.reshape(-1) if rng.random() < 0.5 else array[None]
        if kind == "nonfinite":
            array.flat[int(rng.integers(array.size))] = rng.choice([np.nan, np.inf, -np.inf])
        if kind == "object":
            np.save(path, np.array([{"a": 1}, None], dtype=object), allow_pickle=True)
        else:
            np.save(path, array, allow_pickle=False)
        blob = bytearray(path.read_bytes())
        if kind == "truncate":
            blob = blob[: int(rng.integers(0, len(blob)))]
        elif kind == "flip_header":
            for j in rng.integers(0, min(len(blob), 128), int(rng.integers(1, 8))):
                blob[j] = int(rng.integers(0, 256))
        elif kind == "shape":
            blob = blob.replace(
                b"(%d, 263)" % array.shape[0], b"(%d, 263)" % int(rng.integers(10**9, 10**15))
            )
        elif kind == "garbage":
            blob = bytearray(rng.integers(0, 256, int(rng.integers(0, 400)), dtype=np.uint8).tobytes())
        path.write_bytes(bytes(blob))
        start = time.monotonic()
        try:
            with hang_guard(HANG_SECONDS):
                problem = check_motion_file(path, feature_dim=263)
            clear = problem is None or isinstance(problem, str)
            message = problem or "accepted"
        except Exception as e:  # what is counted here (a hang too: the guard's TimeoutError)
            clear, message = False, f"{type(e).__name__}: {e}"
        out.append(
            {
                "input": f"{kind} {path.name}",
                "clear": clear,
                "message": message,
                "seconds": round(time.monotonic() - start, 4),  # printed, never a criterion
            }
        )
    return out


HANG_SECONDS = 120.0  # a file check that takes this long hangs: a guard, far above any real check


@contextlib.contextmanager
def hang_guard(seconds: float):
    """Raise TimeoutError in the block after `seconds` (a hang, not a slow check); no-op without SIGALRM."""

    def hung(*_):
        raise TimeoutError(f"no answer after {seconds:.0f} s: the check hangs")

    if not hasattr(signal, "setitimer"):
        yield
        return
    previous = signal.signal(signal.SIGALRM, hung)
    signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--kills", type=int, default=10)
    parser.add_argument("--kills-per-run", type=int, default=2)
    parser.add_argument("--npy", type=int, default=200, help="malformed motion files to try")
    parser.add_argument("--no-checkpoints", action="store_true", help="skip the bad-checkpoint runs")
    parser.add_argument(
        "--bad-configs", type=int, default=len(BAD_CONFIGS), help="how many bad configs to try"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path)
    parser.add_argument("--keep", type=Path, help="work directory to keep (default: a temporary one)")
    args = parser.parse_args()
    rng = random.Random(args.seed)
    root = args.keep or Path(tempfile.mkdtemp(prefix="motion-rvq-faults-"))
    root.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    reference, step_time = reference_run(root)
    phases = [PHASES[i % len(PHASES)] for i in range(args.kills)]
    rng.shuffle(phases)
    runs = []
    for index, start in enumerate(range(0, args.kills, args.kills_per_run)):
        run_phases = phases[start : start + args.kills_per_run]
        runs.append(kill_and_resume_run(root, index, run_phases, rng, reference, step_time))
        print(f"run {index}: kills (phase, steps done, resumed from, landed in phase) "
              f"{[(k.phase, k.killed_at_step, k.resumed_from, k.landed) for k in runs[-1].kills]}, "
              f"recovered {runs[-1].recovered} {runs[-1].detail}", flush=True)  # fmt: skip
    sigterm = sigterm_run(root, reference, rng)
    print(f"SIGTERM: {sigterm}", flush=True)
    motions = malformed_motions(root, args.npy, args.seed)
    inputs = (
        bad_configs(root, args.bad_configs)
        + ([] if args.no_checkpoints else bad_checkpoints(root, root / "reference"))
        + motions
    )
    kills = [k for r in runs for k in r.kills]
    unclear = [i for i in inputs if not i["clear"]]
    figures = {
        "faults_injected": len(kills) + 1,
        "sigkills": len(kills),
        "sigkills_by_phase": {p: sum(k.phase == p for k in kills) for p in PHASES},
        "sigkills_landed_in_phase": sum(k.landed for k in kills),
        "runs": len(runs),
        "runs_recovered_bitwise": sum(r.recovered for r in runs),
        "most_steps_lost": max((k.lost for k in kills), default=0),
        "checkpoint_interval": EVERY,
        "partial_files_seen": sum(len(k.partial_files) for k in kills),
        "sigterm": sigterm,
        "bad_inputs_tried": len(inputs),
        "bad_configs": min(args.bad_configs, len(BAD_CONFIGS)),
        "bad_checkpoints": 0 if args.no_checkpoints else 6,
        "malformed_motion_files": args.npy,
        "crashes_without_clear_message": len(unclear),
        "unclear": unclear,
        "slowest_motion_file_check_seconds": max((m["seconds"] for m in motions), default=0.0),
        "seconds": round(time.monotonic() - t0, 1),
    }
    ok = (
        figures["runs_recovered_bitwise"] == len(runs)
        and len(kills) == args.kills
        and figures["most_steps_lost"] <= EVERY
        and figures["partial_files_seen"] == 0
        and sigterm["ok"]
        and sigterm["resumed_bitwise"]
        and not unclear
    )
    figures["ok"] = ok
    print(
        f"faults injected {figures['faults_injected']} ({len(kills)} SIGKILL: "
        + ", ".join(f"{v} {k}" for k, v in figures["sigkills_by_phase"].items())
        + f"; 1 SIGTERM), runs recovered bitwise {figures['runs_recovered_bitwise']}/{len(runs)} "
        f"(+ SIGTERM run: {sigterm['resumed_bitwise']}), most steps lost {figures['most_steps_lost']} "
        f"(checkpoint every {EVERY}), partial files {figures['partial_files_seen']}, "
        f"bad inputs tried {figures['bad_inputs_tried']}, crashes without a clear message {len(unclear)}, "
        f"slowest motion-file check {figures['slowest_motion_file_check_seconds']:.3f} s, "
        f"SIGTERM exit after {sigterm['seconds_to_exit']} s"
    )
    for item in unclear:
        print(f"  unclear: {item['input']}: {item['message']}")
    if args.json:
        args.json.write_text(json.dumps(figures, indent=2, default=str) + "\n")
    if not args.keep:
        shutil.rmtree(root, ignore_errors=True)
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
