"""The Optuna search, `motion-rvq-train -m hparams_search=<name>`: real searches of tiny trainings
(killed, continued, with failing trials, read by motion-rvq-summarize), the search space grammar,
the seeded samplers and the ready search's config."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from types import SimpleNamespace

import optuna
import pytest
import yaml
from hydra.core.override_parser.overrides_parser import OverridesParser
from optuna.distributions import CategoricalDistribution, FloatDistribution, IntDistribution
from optuna.trial import TrialState

from motion_rvq.runs.search import BEST_FILE, STUDY_FILE, SearchError, Settings, ask_trial, open_study
from motion_rvq.runs.search_space import search_space

# Trial n is grid point n: (1e-2, 0) completes, (1e-2, 1e30) fails, (1e-3, 0) is killed after its
# first checkpoint and continued, (1e-3, 1e30) fails. At 10 steps lr=1e-3 clearly beats 1e-2.
SEARCH = [
    "-m",
    "hydra/sweeper=search",
    "debug=smoke",
    "callbacks.progress_bar=none",
    "eval_train_split=false",
    "callbacks.num_render_motions=0",
    "optim.warmup_steps=0",
    "trainer.max_steps=10",
    "callbacks.checkpoint.every_n_train_steps=2",
    "optim.lr=choice(1e-2,1e-3)",
    "optim.weight_decay=0,1e30",  # a weight decay of 1e30 makes the loss non-finite at once
    "hydra.sweeper.sampler=grid",
    "hydra.sweeper.n_trials=4",
]


def load(sweep_dir: Path) -> optuna.Study:
    return optuna.load_study(study_name="search", storage=f"sqlite:///{sweep_dir / STUDY_FILE}")


def states(study: optuna.Study) -> list[str]:
    return [t.state.name for t in sorted(study.trials, key=lambda t: t.number)]


@pytest.fixture(scope="module")
def search(commands, tmp_path_factory):
    """A search SIGKILLed (its whole process group) while trial 2 trains, then the same command
    run again to the end."""
    root = tmp_path_factory.mktemp("search")
    sw = root / "sw"
    args = [*SEARCH, f"hydra.sweep.dir={sw}"]
    commands.kill_when(
        "motion-rvq-train", *args, cwd=root / "cwd",
        ready=(sw / "2" / "checkpoints" / "last.ckpt").exists, what="trial 2 checkpointed",
    )  # fmt: skip
    killed = states(load(sw))
    mtimes = {n: (sw / n / "metrics.json").stat().st_mtime_ns for n in ("0", "1")}
    again = commands("motion-rvq-train", *args, cwd=root / "cwd", check=False)
    return SimpleNamespace(sw=sw, killed=killed, mtimes=mtimes, again=again, study=load(sw))


def test_a_killed_search_run_again_continues_the_trial_left_running_and_redoes_no_finished_one(search):
    assert search.killed == ["COMPLETE", "FAIL", "RUNNING"]
    out = search.again.stdout
    assert "continuing trial 2, left running" in out
    assert f"resuming the unfinished job in {search.sw / '2'}" in out
    assert {n: (search.sw / n / "metrics.json").stat().st_mtime_ns for n in ("0", "1")} == search.mtimes
    assert "#0 :" not in out and "#1 :" not in out  # never launched again
    assert states(search.study) == ["COMPLETE", "FAIL", "COMPLETE", "FAIL"]
    assert json.loads((search.sw / "2" / "metrics.json").read_text())["step"] == 10


def test_the_search_finds_the_better_of_two_learning_rates(search):
    trials = {t.number: t for t in search.study.trials}
    assert trials[0].params["optim.lr"] == 1e-2 and trials[2].params["optim.lr"] == 1e-3
    assert trials[2].value < 0.9 * trials[0].value  # a clear win, not a tie broken by noise
    best = search.study.best_trial
    assert best.number == 2
    command = (
        "motion-rvq-train debug=smoke callbacks.progress_bar=none eval_train_split=false "
        "callbacks.num_render_motions=0 optim.warmup_steps=0 trainer.max_steps=10 "
        "callbacks.checkpoint.every_n_train_steps=2 optim.lr=0.001 optim.weight_decay=0"
    )
    assert f"best: trial 2, val/mpjpe_mm {best.value:.6g}" in search.again.stdout
    assert f"  {command}\n" in search.again.stdout
    record = yaml.safe_load((search.sw / BEST_FILE).read_text())
    assert record["trial"] == 2 and record["value"] == pytest.approx(best.value)
    assert record["params"] == {"optim.lr": 1e-3, "optim.weight_decay": 0}
    assert record["command"] == command


def test_a_trial_whose_loss_is_not_finite_is_failed_with_its_error_and_the_search_exits_non_zero(search):
    failed = [t for t in search.study.trials if t.state == TrialState.FAIL]
    assert [t.number for t in failed] == [1, 3] and all(t.value is None for t in failed)
    assert all("NonFiniteLossError" in t.user_attrs["error"] for t in failed)
    assert search.again.returncode == 1
    assert "search trial 3: failed: NonFiniteLossError" in search.again.stdout
    assert f"search {search.sw}: 4 of 4 trials finished, 2 failed" in search.again.stdout
    assert "2 of 4 jobs completed" in search.again.stdout  # SweepStatus, as for a grid sweep


def test_motion_rvq_summarize_reads_a_search_dir_as_a_sweep(search, commands):
    ran = commands("motion-rvq-summarize", str(search.sw), "--quiet")
    assert "4 jobs, 2 failed or incomplete: 1 (failed), 3 (failed)" in ran.stdout
    with (search.sw / "summary.csv").open() as f:
        rows = {row["job"]: row for row in csv.DictReader(f)}
    assert sorted(rows) == ["0", "1", "2", "3"]
    assert [rows[j]["optim.lr"] for j in ("0", "2")] == ["0.01", "0.001"]
    assert float(rows["2"]["val/mpjpe_mm"]) == pytest.approx(search.study.best_value, rel=1e-4)


def parse(*texts: str, params: dict | None = None):
    return search_space(OverridesParser.create(), params or {}, list(texts))


def test_the_override_grammar_gives_the_search_space_and_writes_values_back():
    params, fixed = parse(
        "optim.lr=tag(log, interval(1e-5, 1e-3))",
        "model.num_quantizers=range(2,8,2)",
        "loss.vel_weight=interval(0,4)",
        "+x.depth=tag(int, interval(1, 8))",
        "data=demo",
        "model.num_embeddings=512",
        params={"model.num_embeddings": "choice(256, 512)", "loss.global_weight": "0,1.5"},
    )
    space = {p.name: p.distribution for p in params}
    assert space == {
        "loss.global_weight": CategoricalDistribution([0, 1.5]),
        "optim.lr": FloatDistribution(1e-5, 1e-3, log=True),
        "model.num_quantizers": IntDistribution(2, 6, step=2),
        "loss.vel_weight": FloatDistribution(0, 4),
        "x.depth": IntDistribution(1, 8),
    }
    assert fixed == ["data=demo", "model.num_embeddings=512"]  # fixed on the command line: not searched
    written = {p.name: p for p in params}
    assert written["optim.lr"].override(3.0e-4) == "optim.lr=0.0003"
    assert written["x.depth"].override(3) == "+x.depth=3"
    assert written["loss.global_weight"].override(1.5) == "loss.global_weight=1.5"
    with pytest.raises(SearchError, match="cannot be searched"):
        parse("model.num_embeddings=glob(*)")
    with pytest.raises(SearchError, match="low < high, low > 0 on a log scale"):
        parse("optim.lr=tag(log, interval(0, 1e-3))")


@pytest.mark.parametrize("sampler", ["tpe", "random"])
def test_a_continued_search_asks_the_trials_the_uninterrupted_one_would(sampler):
    """Trial n draws with seed + n: a new process continuing the study (a new Study object and
    sampler on the same storage) asks what the first process would have asked next."""
    params, _ = parse("optim.lr=tag(log, interval(1e-5, 1e-2))", "model.num_embeddings=choice(16, 32, 64)")
    settings = Settings(sampler=sampler, seed=3)

    def run(study: optuna.Study, n: int) -> list[dict]:
        asked = []
        for _ in range(n):
            trial = ask_trial(study, params, settings)
            study.tell(trial, abs(trial.params["optim.lr"] - 3e-4) * trial.params["model.num_embeddings"])
            asked.append(trial.params)
        return asked

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    straight = run(optuna.create_study(), 14)  # past TPE's 10 random start-up trials
    storage = optuna.storages.InMemoryStorage()
    first = run(optuna.create_study(study_name="s", storage=storage), 6)
    continued = run(optuna.load_study(study_name="s", storage=storage), 8)
    assert first + continued == straight
    assert len({p["optim.lr"] for p in straight}) == 14


def test_a_sweep_dir_holding_another_search_is_refused_with_the_differing_keys(tmp_path):
    params, fixed = parse("optim.lr=interval(1e-4,1e-3)", "data=demo")
    open_study(Settings(), tmp_path, params, fixed)
    open_study(Settings(), tmp_path, params, [*fixed, "callbacks.progress_bar=none"])  # how, not what
    other, other_fixed = parse("optim.lr=interval(1e-4,1e-2)", "data=synthetic")
    with pytest.raises(SearchError, match="another search's") as refused:
        open_study(Settings(), tmp_path, other, other_fixed)
    message = str(refused.value)
    assert "data: saved data=demo, given data=synthetic" in message
    assert "optim.lr: saved optim.lr=interval(1e-4,1e-3), given optim.lr=interval(1e-4,1e-2)" in message


def test_the_ready_search_covers_the_learning_rate_loss_weights_and_codebook_size():
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    from motion_rvq.cli.common import CONFIG_DIR

    GlobalHydra.instance().clear()
    with initialize_config_dir(config_dir=CONFIG_DIR, version_base="1.3"):
        cfg = compose("train", overrides=["hparams_search=lr_loss_codebook"], return_hydra_config=True)
    GlobalHydra.instance().clear()
    sweeper = cfg.hydra.sweeper
    assert sweeper._target_ == "hydra_plugins.motion_rvq_search.search_sweeper.SearchSweeper"
    assert cfg.hydra.sweep.dir == "multirun/lr_loss_codebook"  # the same command continues the search
    settings = Settings.of({k: v for k, v in sweeper.items() if k != "_target_"})
    params, fixed = parse(params=settings.params)
    space = {p.name: p.distribution for p in params}
    assert fixed == [] and settings.n_jobs == 1
    assert space["optim.lr"] == FloatDistribution(3e-5, 3e-3, log=True)
    assert space["model.num_embeddings"] == CategoricalDistribution([256, 512, 1024])
    weights = {name for name in space if name.startswith("loss.")}
    assert weights == {f"loss.{key}" for key in cfg.loss if key.endswith("_weight")}
