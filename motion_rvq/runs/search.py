"""A hyperparameter search, `motion-rvq-train -m hparams_search=<name>`: an Optuna study whose
trials are the jobs of a multirun (the sweeper `hydra/sweeper=search`, whose thin plugin class in
hydra_plugins/motion_rvq_search calls `run_search`).

The search space is the sweeper's `params` and the sweeps of the command line, in Hydra's
override grammar (`motion_rvq.runs.search_space`: choice, range, interval, tag(log, ...)).
Every other override (`data=demo`, `trainer.max_steps=100`) goes to every trial, and a key fixed
on the command line is not searched. Trial n runs as job n, in `<hydra.sweep.dir>/n`; its value
is what the job returns, the final `callbacks.checkpoint.monitor` (val/mpjpe_mm). A failed job, or
one without a finite value, is a failed trial with the job's error as its user attr `error`.

The study is SQLite (`study.db` in the sweep dir unless `storage` names another) and only this
process tells it; one search at a time holds the sweep dir's lock. The same command run again
continues: the trials that a killed or SIGTERM-stopped search left running run again in their own
directories (their training resumes from last.ckpt), then new ones are asked until `n_trials`
have finished (completed or failed). Trial n's sampler is seeded with `seed + n`, so a continued
search asks what the uninterrupted one would have.
"""

from __future__ import annotations

import shlex
import sys
from collections.abc import Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml
from omegaconf import OmegaConf

from motion_rvq.atomic import save_json_atomic, save_text_atomic
from motion_rvq.runs.lock import holding
from motion_rvq.runs.search_space import (
    SAMPLERS,
    Param,
    SearchError,
    grid_points,
    make_sampler,
    override_key,
    search_space,
)
from motion_rvq.runs.sweeps import as_number, read_job, rerun_hint, shorten

if TYPE_CHECKING:
    import optuna
    from hydra.core.utils import JobReturn

STUDY_FILE = "study.db"
BEST_FILE = "best_trial.yaml"
# Overrides that may change when a search is run again: they change how trials run, not what they measure.
MAY_CHANGE = ("launcher", "callbacks.progress_bar", "data.num_workers", "data.resident", "model.compile")
NOT_IN_BEST_COMMAND = ("hparams_search", "launcher")  # the best trial's command is one run


@dataclass
class Settings:
    """The sweeper's config (conf/hydra/sweeper/search.yaml), checked."""

    study_name: str = "search"
    storage: str | None = None  # None: sqlite:///<sweep dir>/study.db
    direction: str = "minimize"
    n_trials: int = 20  # finished trials (completed or failed) the study ends with
    n_jobs: int = 1  # trials per launch, which a parallel launcher runs at once
    sampler: str = "tpe"
    seed: int = 0
    max_failures: int | None = None  # no new trials once the study holds this many failed ones
    params: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def of(cls, given: Mapping[str, Any]) -> Settings:
        """Settings from the sweeper config's keys; SearchError naming an unknown key or a bad value."""
        known = [f.name for f in fields(cls)]
        values = {
            str(k): OmegaConf.to_container(v, resolve=True) if OmegaConf.is_config(v) else v
            for k, v in given.items()
        }
        for key in values:
            if key not in known:
                raise SearchError(
                    f"hydra.sweeper.{key}: unknown key; the search sweeper has: {', '.join(known)}"
                )
        settings = cls(**values)
        settings.check()
        return settings

    def check(self) -> None:
        def positive(key: str, value: Any, optional: bool = False) -> None:
            ok = (optional and value is None) or (
                isinstance(value, int) and not isinstance(value, bool) and value >= 1
            )
            if not ok:
                raise SearchError(
                    f"hydra.sweeper.{key}={value!r}: expected an integer >= 1"
                    + (" or null" if optional else "")
                )

        for key, value, allowed in (
            ("sampler", self.sampler, SAMPLERS),
            ("direction", self.direction, ("minimize", "maximize")),
        ):
            if value not in allowed:
                raise SearchError(f"hydra.sweeper.{key}={value!r}: expected one of {', '.join(allowed)}")
        positive("n_trials", self.n_trials)
        positive("n_jobs", self.n_jobs)
        positive("max_failures", self.max_failures, optional=True)
        if not isinstance(self.seed, int) or isinstance(self.seed, bool):
            raise SearchError(f"hydra.sweeper.seed={self.seed!r}: expected an integer")
        if not isinstance(self.params, dict):
            raise SearchError(
                f"hydra.sweeper.params={self.params!r}: expected a mapping of config keys to search spaces"
            )


def ask_trial(
    study: optuna.Study, params: Sequence[Param], settings: Settings, grid: Sequence[dict] | None = None
) -> optuna.Trial:
    """A new trial n: the grid's point n, or values drawn by a sampler seeded with `seed + n`, so
    that a search continued after a kill asks what the uninterrupted search would have."""
    number = len(study.get_trials(deepcopy=False))
    study.sampler = make_sampler(settings.sampler, settings.seed + number)
    if grid is not None:
        study.enqueue_trial(grid[number])
    return study.ask({p.name: p.distribution for p in params})


def signature(params: Sequence[Param], fixed: Sequence[str], direction: str) -> dict[str, Any]:
    """What makes two searches the same study: the space, the fixed overrides, the direction."""
    from optuna.distributions import distribution_to_json

    return {
        "direction": direction,
        "params": {p.name: distribution_to_json(p.distribution) for p in params},
        "spelled": {p.name: p.text for p in params},
        "fixed": {override_key(f): f for f in fixed if override_key(f) not in MAY_CHANGE},
    }


def differences(saved: Mapping[str, Any], given: Mapping[str, Any]) -> list[str]:
    """'what: saved X, given Y' for each difference of two signatures."""
    out = []
    if saved.get("direction") != given["direction"]:
        out.append(f"direction: saved {saved.get('direction')}, given {given['direction']}")
    for part, shown in (("params", "spelled"), ("fixed", "fixed")):
        old, new = saved.get(part, {}), given[part]
        for key in sorted(set(old) | set(new)):
            if old.get(key) != new.get(key):
                before, after = saved.get(shown, {}).get(key, "not given"), given[shown].get(key, "not given")
                out.append(f"{key}: saved {before}, given {after}")
    return out


def open_study(
    settings: Settings, sweep_dir: Path, params: Sequence[Param], fixed: Sequence[str]
) -> optuna.Study:
    """The study of this sweep dir, created or continued; SearchError when it holds another search."""
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    storage = settings.storage or f"sqlite:///{(sweep_dir / STUDY_FILE).resolve()}"
    try:
        study = optuna.create_study(
            study_name=settings.study_name, storage=storage, direction=settings.direction, load_if_exists=True
        )
    except Exception as e:  # storages raise many kinds
        raise SearchError(
            f"hydra.sweeper.storage={storage}: cannot open the study: {shorten(str(e))}"
        ) from None
    wanted = signature(params, fixed, settings.direction)
    saved = study.user_attrs.get("search")
    if saved is None:
        study.set_user_attr("search", wanted)
    elif differences(saved, wanted):
        raise SearchError(
            f"the study {settings.study_name!r} in {storage} is another search's; rerun it with its "
            "overrides, or give this one another hydra.sweep.dir (or hydra.sweeper.study_name):\n  "
            + "\n  ".join(differences(saved, wanted))
        )
    return study


@dataclass(frozen=True)
class Outcome:
    """What a trial's job came to: complete (with its value), failed (with why) or interrupted."""

    state: str
    value: float | None = None
    reason: str = ""


def job_outcome(ret: JobReturn, job_dir: Path, monitor: str) -> Outcome:
    """The outcome of a launched job from what it returned and its metrics.json."""
    from hydra.core.utils import JobStatus

    if ret.status == JobStatus.FAILED:
        try:
            ret.return_value  # noqa: B018 (raises the job's exception)
        except Exception as e:
            return Outcome("failed", reason=shorten(f"{type(e).__name__}: {e}"))
    job = read_job(job_dir, job_dir.name)
    if job.status == "interrupted":
        return Outcome("interrupted")
    if job.status != "completed":
        return Outcome("failed", reason=job.error or f"{job_dir}/metrics.json says {job.status!r}")
    value = as_number(ret.return_value)
    if value is None:
        return Outcome(
            "failed", reason=f"the job completed without a finite {monitor} ({ret.return_value!r})"
        )
    return Outcome("complete", value)


def tell(study: optuna.Study, trial: optuna.Trial, outcome: Outcome) -> None:
    """The study learns a finished trial: its value, or FAIL with the reason as user attr `error`."""
    from optuna.trial import TrialState

    if outcome.state == "complete":
        study.tell(trial, outcome.value)
        return
    trial.set_user_attr("error", outcome.reason)
    study.tell(trial, state=TrialState.FAIL)


def consecutive(trials: Sequence[optuna.Trial]) -> list[list[optuna.Trial]]:
    """The trials in runs of consecutive numbers, each one launch (a launcher numbers its jobs
    from an initial index)."""
    runs: list[list[optuna.Trial]] = []
    for trial in sorted(trials, key=lambda t: t.number):
        if runs and runs[-1][-1].number + 1 == trial.number:
            runs[-1].append(trial)
        else:
            runs.append([trial])
    return runs


class Search:
    """One run of the search command over an open study: the trials a stopped search left
    running, then new ones, `n_jobs` per batch, until `n_trials` have finished."""

    def __init__(
        self, sweeper: Any, settings: Settings, params: list[Param], fixed: list[str], study: optuna.Study
    ) -> None:
        self.sweeper, self.settings, self.params, self.fixed = sweeper, settings, params, fixed
        self.study = study
        self.sweep_dir = Path(sweeper.config.hydra.sweep.dir)
        self.monitor = str(sweeper.config.callbacks.checkpoint.monitor)
        self.grid = grid_points(params) if settings.sampler == "grid" else None
        self.n_trials = settings.n_trials if self.grid is None else min(settings.n_trials, len(self.grid))
        self.stopped = ""

    def overrides(self, trial: optuna.Trial) -> list[str]:
        """The trial's job overrides: the fixed ones, then its values."""
        return [*self.fixed, *(p.override(trial.params[p.name]) for p in self.params)]

    def counts(self) -> tuple[int, int]:
        """(finished, failed) trials of the study."""
        from optuna.trial import TrialState

        trials = self.study.get_trials(deepcopy=False)
        return sum(t.state.is_finished() for t in trials), sum(t.state == TrialState.FAIL for t in trials)

    def run(self) -> list[Sequence[JobReturn]]:
        """Run the trials; the launchers' returns, batch by batch."""
        from optuna.trial import Trial, TrialState

        running = self.study.get_trials(deepcopy=False, states=(TrialState.RUNNING,))
        left = [Trial(self.study, t._trial_id) for t in sorted(running, key=lambda t: t.number)]
        if left:
            print(
                f"search {self.sweep_dir}: continuing trial {', '.join(str(t.number) for t in left)}, left running"
            )
        returns: list[Sequence[JobReturn]] = []
        while not self.stopped:
            finished, failed = self.counts()
            size = min(self.settings.n_jobs, self.n_trials - finished)
            if size <= 0:
                break
            if self.settings.max_failures is not None and failed >= self.settings.max_failures:
                self.stopped = (
                    f"{failed} trials failed (hydra.sweeper.max_failures={self.settings.max_failures})"
                )
                break
            batch, left = left[:size], left[size:]
            batch += [
                ask_trial(self.study, self.params, self.settings, self.grid) for _ in range(size - len(batch))
            ]
            composed = []
            for trial in batch:
                problem = compose_problem(self.sweeper, self.params, self.overrides(trial))
                if problem is None:
                    composed.append(trial)
                else:  # recorded where SweepStatus and motion-rvq-summarize read it
                    reason = f"the trial's overrides do not compose: {problem}"
                    save_json_atomic(
                        self.sweep_dir / str(trial.number) / "metrics.json",
                        {"status": "failed", "error": reason},
                    )
                    self.finish(trial, Outcome("failed", reason=reason))
            for trials in consecutive(composed):
                returns.append(self.launch(trials))
        return returns

    def launch(self, trials: list[optuna.Trial]) -> Sequence[JobReturn]:
        """Launch the trials (consecutive numbers) as jobs numbered by the trials, and tell them."""
        overrides = [self.overrides(t) for t in trials]
        rets = self.sweeper.launcher.launch(overrides, initial_job_idx=trials[0].number)
        for trial, ret in zip(trials, rets, strict=True):
            job_dir = self.sweep_dir / str(trial.number)
            if ret.hydra_cfg is not None:
                job_dir = Path(ret.hydra_cfg.hydra.runtime.output_dir)
            self.finish(trial, job_outcome(ret, job_dir, self.monitor))
        return rets

    def finish(self, trial: optuna.Trial, outcome: Outcome) -> None:
        """Tell the study and say what the trial came to."""
        if outcome.state == "interrupted":
            self.stopped = (
                f"trial {trial.number} was interrupted; {rerun_hint(self.sweep_dir)} to continue it"
            )
            print(f"search trial {trial.number}: interrupted (SIGTERM), left running in the study")
            return
        trial.set_user_attr("overrides", [p.override(trial.params[p.name]) for p in self.params])
        tell(self.study, trial, outcome)
        if outcome.state == "failed":
            print(f"search trial {trial.number}: failed: {outcome.reason}")
            return
        best = self.study.best_trial
        print(
            f"search trial {trial.number}: {self.monitor} {outcome.value:.6g} (best: trial {best.number}, {best.value:.6g})"
        )

    def best_command(self, trial: optuna.FrozenTrial) -> str:
        """The command line of one run with the trial's config (`hparams_search` and `launcher` left out)."""
        words = [f for f in self.fixed if override_key(f) not in NOT_IN_BEST_COMMAND]
        words += [p.override(trial.params[p.name]) for p in self.params]
        return " ".join(["motion-rvq-train", *map(shlex.quote, words)])

    def report(self) -> None:
        """The end-of-search lines; the best trial's value and command line, also in best_trial.yaml."""
        from optuna.trial import TrialState

        finished, failed = self.counts()
        print(
            f"search {self.sweep_dir}: {finished} of {self.n_trials} trials finished, {failed} failed"
            + (f"; stopped: {self.stopped}" if self.stopped else "")
        )
        if failed and not self.stopped:
            print(
                f"  failed trials count toward n_trials ({self.n_trials}): the same command asks no more; "
                "a larger hydra.sweeper.n_trials asks new ones"
            )
        if not self.study.get_trials(deepcopy=False, states=(TrialState.COMPLETE,)):
            print(f"  no trial completed; see {self.sweep_dir}/<trial>/metrics.json (and error.log, if any)")
            return
        best = self.study.best_trial
        command = self.best_command(best)
        record = {
            "study": self.settings.study_name,
            "trial": best.number,
            "metric": self.monitor,
            "value": best.value,
            "params": dict(best.params),
            "job_dir": str(self.sweep_dir / str(best.number)),
            "command": command,
        }
        save_text_atomic(self.sweep_dir / BEST_FILE, yaml.safe_dump(record, sort_keys=False, width=10**6))
        print(f"best: trial {best.number}, {self.monitor} {best.value:.6g} (in {self.sweep_dir / BEST_FILE})")
        print(f"  {command}")


_ABSENT = object()


def compose_problem(sweeper: Any, params: Sequence[Param], overrides: list[str]) -> str | None:
    """Why a job of these overrides cannot be composed, or a searched key is not in the config
    (without its `+`), or None."""
    for p in params:
        if "+" not in p.key and OmegaConf.select(sweeper.config, p.name, default=_ABSENT) is _ABSENT:
            return f"{p.text}: unknown key {p.name!r} in the config (use +{p.name}=... to add a key)"
    try:
        sweeper.hydra_context.config_loader.load_sweep_config(sweeper.config, overrides)
    except Exception as e:  # Hydra raises several kinds
        return " ".join(str(e).split())
    return None


def run_search(sweeper: Any, arguments: list[str]) -> list[Sequence[JobReturn]]:
    """The sweeper's `sweep`: check the search, take the sweep dir's lock, run the trials, report.
    A search that cannot run: one line on stderr and exit code 2 (1 when another search holds
    the sweep dir). Failed trials make the exit code 1 after, from SweepStatus."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    cfg = sweeper.config
    sweep_dir = Path(cfg.hydra.sweep.dir)
    try:
        settings = Settings.of(sweeper.settings)
        if not OmegaConf.select(cfg, "callbacks.checkpoint.monitor"):
            raise SearchError(
                "callbacks.checkpoint.monitor=null: a search minimises the monitored metric; set one (val/mpjpe_mm)"
            )
        parser = OverridesParser.create(config_loader=sweeper.hydra_context.config_loader)
        params, fixed = search_space(parser, settings.params, arguments)
        if not params:
            raise SearchError(
                "nothing to search: give hydra.sweeper.params, or a sweep such as 'optim.lr=interval(1e-4,1e-3)'"
            )
        if settings.sampler == "grid":
            grid_points(params)  # a continuous key fails here
        problem = compose_problem(sweeper, params, [*fixed, *(p.first() for p in params)])
        if problem:
            raise SearchError(f"the search's overrides do not compose: {problem}")
        with one_search_in(sweep_dir):
            search = Search(sweeper, settings, params, fixed, open_study(settings, sweep_dir, params, fixed))
            save_text_atomic(sweep_dir / "multirun.yaml", OmegaConf.to_yaml(cfg))
            returns = search.run()
            search.report()
        return returns
    except SearchError as e:
        print(f"motion-rvq-train: {e}", file=sys.stderr)
        sys.exit(2)


@contextmanager
def one_search_in(sweep_dir: Path) -> Iterator[None]:
    """While the block runs, this search holds the sweep dir's lock (motion_rvq.runs.lock): a
    second search there exits 1 naming the first; a killed search's lock is taken over."""
    with holding(sweep_dir, "motion-rvq-train", who="a search", speaker=f"search {sweep_dir}"):
        yield
