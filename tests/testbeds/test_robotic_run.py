"""RoboticSequence fine-tuning cells, end to end on real Meta-World at tiny budgets."""

from __future__ import annotations

import copy
import dataclasses
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from forgetting_bench import registry
from forgetting_bench.agents.families import SAC_FAMILY
from forgetting_bench.errors import ConfigError
from forgetting_bench.experiment.executor import run_cells
from forgetting_bench.experiment.matrix import load_matrix, parse_matrix
from forgetting_bench.methods import MethodConfig
from forgetting_bench.runs.rundir import RunDirectory
from forgetting_bench.testbeds.robotic import learner as robotic_learner
from forgetting_bench.testbeds.robotic import run as robotic
from forgetting_bench.testbeds.robotic.env import SequenceExpert, make_robotic_sequence
from forgetting_bench.testbeds.robotic.learner import evaluation_seeds, success_row
from forgetting_bench.testbeds.robotic.pretrained import pretrain
from forgetting_bench.testbeds.robotic.run import (
    Probes,
    RoboticConfig,
    _cka,
    _settings,
    _start_finetuning,
    cache_dir,
    run_robotic,
)
from forgetting_bench.testbeds.robotic.sequences import load_sequence
from forgetting_bench.vpt.training import EarlyStopping

TINY = dict(
    sequence="drawer-pick", steps=300, eval_every=150, eval_episodes=1, width=16, depth=1,
    pretrain_episodes=2, pretrain_epochs=2, learning_starts=100, buffer_size=1_000,
    probe_states=64, pretrain_retained_transitions=100,
)  # fmt: skip


def method(name: str, **params: object) -> MethodConfig:
    """Method ``name`` as a matrix cell gets it (BC's and EM's memory small, as TINY's)."""
    if name in ("bc", "em"):
        params.setdefault("memory_size", 50)
    return registry.methods[name].configure(name, params)


@pytest.fixture(scope="module")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("pretrained")


def _artefacts(cache: Path) -> list[Path]:
    return [p for p in cache.iterdir() if not p.name.startswith(".")]


@pytest.fixture(autouse=True)
def _use_cache(cache: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("FORGETTING_BENCH_CACHE", str(cache))


def test_a_finetuning_run_records_success_per_stage_and_the_probes(cache: Path) -> None:
    assert cache_dir() == cache
    result = run_robotic(RoboticConfig(**TINY), seed=0, method=method("finetune"))
    metrics = result.metrics
    assert metrics["step"].tolist() == [0, 150, 300]
    success = ["success", "all_solved", "stage0", "stage1"]
    success += [f"{c}_det" for c in success]  # the deterministic episode, beside the stochastic
    for column in (*success, "expert_loglik", "prior_loglik", "kl_prior", "alpha",
                   "log_std_stage1"):  # fmt: skip
        assert column in metrics and metrics[column].notna().all()
    assert metrics[success].stack().between(0, 1).all()
    assert (metrics["success"] >= metrics["all_solved"]).all()
    start = metrics.iloc[0]
    assert start["kl_prior"] == pytest.approx(0, abs=1e-6)  # before fine-tuning: the prior itself
    # Post-activation CKA of every trunk layer (depth 1) and the pre-trained stage's own head.
    cka = {c for c in metrics if c.startswith("cka/")}
    assert cka == {
        "cka/actor.layer1", "cka/actor.head1",
        *(f"cka/critic.qf{i}.{part}" for i in (0, 1) for part in ("layer1", "head1")),
    }  # fmt: skip
    assert all(start[c] == pytest.approx(1.0) for c in cka)
    assert metrics.iloc[-1]["kl_prior"] > 0  # fine-tuning moved the policy
    # Forgetting is summarised for the pre-trained stage only (pick-place, stage 1).
    assert "stage1_max_drop" in result.summary and "stage0_max_drop" not in result.summary
    assert {"success_final", "all_solved_final", "all_solved_mean"} <= set(result.summary)
    assert len(_artefacts(cache)) == 1  # one pre-trained artefact


def test_whole_sequence_success_is_the_fraction_of_stages_solved() -> None:
    """FPC Algorithm 2 scores an episode by its solved stages; Fig. 3 plots them over N. A
    policy that solves drawer-open but never pick-place has success 1/2 per solved episode and
    never solves all stages."""
    env = make_robotic_sequence("drawer-pick")
    expert = SequenceExpert(env)

    def first_stage_only(obs: np.ndarray, deterministic: bool) -> np.ndarray:
        return expert(obs) if env.stage == 0 else np.zeros(env.action_space.shape, np.float32)

    row = success_row(env, first_stage_only, evaluation_seeds(0, 2))
    assert row["stage0"] > 0 and row["stage1"] == 0
    assert row["success"] == pytest.approx(row["stage0"] / 2)  # same layouts alone and in sequence
    assert row["all_solved"] == 0 and row["all_solved_det"] == 0
    assert row["success_det"] == pytest.approx(row["stage0_det"] / 2)


def test_evaluation_uses_one_fixed_set_of_layouts_that_no_other_run_seed_shares() -> None:
    per_seed = {seed: evaluation_seeds(seed, 10) for seed in range(50)}
    assert all(len(set(s)) == 11 for s in per_seed.values())
    everything = [s for seeds in per_seed.values() for s in seeds]
    assert len(set(everything)) == len(everything)  # no run seed reuses another's layouts
    assert evaluation_seeds(3, 10) == per_seed[3]  # the same at every evaluation point


@pytest.fixture(scope="module")
def started(cache: Path):
    """The pre-trained agent of TINY, its π_pre and its retained transitions."""
    config = RoboticConfig(**TINY)
    artefact = pretrain(config.pretrain_config(0), cache)
    env = make_robotic_sequence(config.sequence)
    return config, artefact, env


def _load(started, name: str = "finetune"):
    config, artefact, env = started
    settings = _settings(SAC_FAMILY, config, 0, method(name))
    model = SAC_FAMILY.load(artefact.model_path, env, **settings)
    return model, copy.deepcopy(model.policy), artefact.transitions(), settings


def _heads(network) -> dict[str, torch.Tensor]:
    return {
        name: param.detach().clone()
        for name, param in network.named_parameters()
        if ".heads." in f".{name}"
    }


@pytest.mark.parametrize("reset", ["actor+critic", "actor"])
def test_bc_captures_pi_pre_before_the_last_layer_is_reset(started, reset: str) -> None:
    config, _, _ = started
    model, prior, retained, settings = _load(started)
    config = dataclasses.replace(config, reset_last_layer=reset)
    critic_heads = _heads(model.critic)
    model = _start_finetuning(SAC_FAMILY, model, method("bc"), config, retained, settings, 0)
    (bc,) = model.regularisers
    stored = bc.memory.rows
    with torch.no_grad():
        mean, log_std, _ = prior.actor.get_action_dist_params(stored["observations"])
    torch.testing.assert_close(stored["mean"], mean)  # π_pre's outputs, not the reset heads'
    torch.testing.assert_close(stored["log_std"], log_std)
    assert bc.penalty(model.actor, stored["observations"]).item() > 0  # the reset moved the heads
    after = _heads(model.critic)
    changed = [not torch.equal(before, after[name]) for name, before in critic_heads.items()]
    assert all(changed) if reset == "actor+critic" else not any(changed)
    torch.testing.assert_close(model.critic.state_dict(), model.critic_target.state_dict())


def test_reset_default_is_none_and_the_matrix_resets_actor_and_critics() -> None:
    assert RoboticConfig().reset_last_layer == "none"
    (matrix, _) = load_matrix("reset-last-layer")
    values = {c.config.reset_last_layer for c in matrix.cells("smoke")}
    assert values == {"none", "actor+critic"}


def test_output_cka_of_a_head_ignores_the_heads_it_does_not_use(started) -> None:
    """Changing only stage 0's heads (drawer-open's, never used on the pick-place probe states)
    leaves the pick-place heads' CKA and every trunk layer's at 1."""
    config, _, env = started
    model, prior, retained, _ = _load(started)
    probes = Probes.sample(retained, config.probe_states, 0, env.one_hot_slice)
    assert set(probes.stages.tolist()) == {1}
    out = model.actor.heads.out_dim
    with torch.no_grad():
        model.actor.heads.linear.weight[:out].normal_()  # head 0's rows only
        for q in model.critic.q_networks:
            q.heads.linear.weight[:1].normal_()
    row = _cka(SAC_FAMILY, prior, model.policy, probes, known=[1])
    assert row and all(value == pytest.approx(1.0) for value in row.values()), row


def test_a_method_s_parameters_reach_its_regularisers_from_the_registry() -> None:
    for name, spec in registry.methods.items():
        if len(spec.regularisers) != 1 or "coef" not in spec.parameters():  # A-GEM, PackNet
            continue
        (reg,) = method(name, coef=3.0).regularisers(0)
        assert type(reg) is registry.regularisers[spec.regularisers[0].regulariser]
        assert reg.coef == 3.0
    (bc,) = method("bc", memory_size=40, batch_size=8).regularisers(0)
    assert bc.memory.capacity == 40 and bc.memory.batch_size == 8
    (kl,) = method("kl", mode="vpt", decay=0.99, floor=0.1).regularisers(0)
    assert (kl.mode, kl.decay, kl.floor) == ("vpt", 0.99, 0.1) and kl.replaces_entropy
    assert [r.target for r in method("l2", critic_coef=0.5).regularisers(0)] == ["actor", "critic"]
    (actor_only,) = method("l2").regularisers(0)  # critic_coef 0: no critic regulariser
    assert actor_only.target == "actor"
    assert method("finetune").regularisers(0) == [] and method("em").regularisers(0) == []
    assert method("em", memory_size=7).memory_size == 7 and method("finetune").memory_size is None
    (vpt,) = method("vpt-kl-last").regularisers(0)  # VPT's KL with its own defaults
    assert (vpt.mode, vpt.coef, vpt.decay, vpt.floor) == ("vpt", 0.5, 0.9999, 0.05)
    assert method("vpt-kl-last").train_last == 2 and method("vpt-kl").train_last is None


def test_the_regularisers_draw_from_the_run_s_seed(monkeypatch: pytest.MonkeyPatch) -> None:
    """On one π_pre and one set of retained states, run seeds 0 and 1 keep different BC
    memories (and draw different first batches) and average EWC's Fisher over different
    states; the same run seed keeps the same."""
    pretrain_of = robotic.pretrain  # every run seed on seed 0's pre-training: only the run differs
    monkeypatch.setattr(
        robotic, "pretrain", lambda c, cache: pretrain_of(dataclasses.replace(c, seed=0), cache)
    )

    def started(seed: int, name: str, **params: object):
        learner = robotic.FamilyLearner(RoboticConfig(**TINY), seed, method(name, **params))
        assert len(learner.retained) > 100  # more than either keeps: a subset is drawn
        learner.start()
        (regulariser,) = learner.model.regularisers
        return regulariser

    bc = [started(seed, "bc") for seed in (0, 1, 0)]
    kept = [reg.memory.rows["observations"] for reg in bc]
    batches = [reg.memory.sample()["observations"] for reg in bc]
    assert not torch.equal(kept[0], kept[1]) and torch.equal(kept[0], kept[2])
    assert not torch.equal(batches[0], batches[1]) and torch.equal(batches[0], batches[2])
    ewc = [started(seed, "ewc", n_states=64) for seed in (0, 1, 0)]
    fisher = [torch.cat([f.flatten() for f in reg.fisher.values()]) for reg in ewc]
    assert not torch.equal(fisher[0], fisher[1]) and torch.equal(fisher[0], fisher[2])


def test_a_run_says_what_its_memories_hold() -> None:
    """``memory_held``: BC's and EM's memories hold what pre-training retained, which is fewer
    than a ``memory_size`` above it (said, not hidden), and all of a smaller one."""
    for name in ("bc", "em"):
        learner = robotic.FamilyLearner(RoboticConfig(**TINY), 0, method(name, memory_size=10**6))
        learner.start()
        retained = len(learner.retained)
        held = retained if name == "bc" else min(retained, TINY["buffer_size"] - 1)
        assert learner.summary() == {"memory_held": {name: held},
                                     "retained_transitions": retained}  # fmt: skip
        small = robotic.FamilyLearner(RoboticConfig(**TINY), 0, method(name, memory_size=40))
        small.start()
        assert small.summary()["memory_held"] == {name: 40}
    learner = robotic.FamilyLearner(RoboticConfig(**TINY), 0, method("finetune"))
    learner.start()
    assert learner.summary() == {}


def _weights_at_evaluations(monkeypatch: pytest.MonkeyPatch) -> list[dict[str, torch.Tensor]]:
    """Record the agent's weights at every evaluation (both paths evaluate with ``_evaluate``)
    into the list returned."""
    seen, evaluate = [], robotic._evaluate

    def recording(family, model, *args, **kwargs):
        seen.append({k: v.detach().clone() for k, v in model.policy.state_dict().items()})
        return evaluate(family, model, *args, **kwargs)

    monkeypatch.setattr(robotic, "_evaluate", recording)
    return seen


@pytest.mark.slow
def test_training_does_not_depend_on_the_evaluation_s_episodes(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The evaluation's stochastic actions come from generators of its own, so two runs that
    differ only in ``eval_episodes`` train the same weights, bit for bit (the evaluation at 0
    plays before SAC's first update at 100)."""
    weights = _weights_at_evaluations(monkeypatch)
    for episodes in (1, 2):
        config = RoboticConfig(**{**TINY, "steps": 150, "eval_every": 150,
                                  "eval_episodes": episodes})  # fmt: skip
        run_robotic(config, 0, method("finetune"))
    one, two = weights[1], weights[3]  # after training, in either run
    assert one.keys() == two.keys()
    assert all(torch.equal(one[name], two[name]) for name in one)
    assert not all(torch.equal(weights[0][name], one[name]) for name in one)  # it trained


@pytest.mark.slow
def test_the_evaluation_s_actions_are_the_run_seed_s_and_the_step_s(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Evaluating π_pre at step 0, run seed 1 plays the same actions alone and after seed 0 in
    a seed batch: what the evaluation draws depends on its run's seed and step, not on what
    was drawn before it."""
    monkeypatch.setenv("FORGETTING_BENCH_CACHE", str(tmp_path))  # seed 1's pre-training too
    played: dict[tuple, np.ndarray] = {}
    play = robotic_learner.run_episode

    def recording(env, policy, seed: int, **options: int):
        actions: list[np.ndarray] = []

        def act(obs: np.ndarray) -> np.ndarray:
            actions.append(np.array(policy(obs)))
            return actions[-1]

        ended = play(env, act, seed, **options)
        played.setdefault((seed, *sorted(options.items())), np.stack(actions))  # step 0's
        return ended

    monkeypatch.setattr(robotic_learner, "run_episode", recording)
    config = RoboticConfig(**{**TINY, "steps": 150, "eval_every": 150})
    run_robotic(config, 1, method("finetune"))
    alone = dict(played)
    played.clear()
    robotic.run_robotic_seeds(config, [0, 1], method("finetune"), [None, None])
    assert len(alone) == 2 * 3 and set(alone) < set(played)  # 2 layouts x (sequence, 2 stages)
    for episode, actions in alone.items():
        np.testing.assert_array_equal(played[episode], actions)


def test_a_cell_s_pretraining_is_checked_when_its_config_is_made() -> None:
    """A pre-training the cell could not make is refused when the matrix is read, not in a
    worker: here more labelled episodes than there are episodes."""
    bad = r"invalid pretrain_labelled_episodes=100; valid: 2 \.\. pretrain_episodes - 1 = "
    with pytest.raises(ConfigError, match=bad):
        RoboticConfig(**{**TINY, "pretrain": "vpt", "pretrain_labelled_episodes": 100})
    assert RoboticConfig(**{**TINY, "pretrain_labelled_episodes": 100}).pretrain == "bc"
    # VPT's held-out criterion is the cell's to set (the smoke presets cap its epochs).
    vpt = {**TINY, "pretrain": "vpt", "pretrain_episodes": 3, "pretrain_labelled_episodes": 2}
    config = RoboticConfig(**{**vpt, "pretrain_patience": 3, "pretrain_max_epochs": 7})
    assert config.pretrain_config(seed=0).stopping() == EarlyStopping(patience=3, max_epochs=7)
    with pytest.raises(ConfigError, match="invalid pretrain_max_epochs=0; valid: >= 1"):
        RoboticConfig(**{**vpt, "pretrain_max_epochs": 0})


def test_robotic_cells_record_the_resolved_sequence_and_agent() -> None:
    (cell, *_) = load_matrix("main:smoke")[0].cells()
    sequence = load_sequence(cell.config.sequence)
    resolved = cell.to_dict()["resolved"]
    assert resolved["sequence"] == {
        "name": sequence.name, "version": sequence.version,
        "stages": list(sequence.stages), "pretrained": list(sequence.pretrained),
    }  # fmt: skip
    assert resolved["agent"]["algorithm"] == "RegularisedSAC"
    assert resolved["agent"]["hyperparameters"]["learning_rate"] == 1e-3  # FPC App. B.1
    (toy, *_) = load_matrix("toy:smoke")[0].cells()
    assert "resolved" not in toy.to_dict()


@pytest.mark.slow
def test_results_do_not_depend_on_the_callers_thread_count(
    cache: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The cell's ``threads`` (part of its config) is what the run computes with, whatever the
    worker was given (``--workers`` / ``--threads-per-worker``)."""
    config = RoboticConfig(**{**TINY, "steps": 150})
    seen, evaluate = [], robotic._evaluate

    def observed(*args, **kwargs):
        seen.append(torch.get_num_threads())
        return evaluate(*args, **kwargs)

    monkeypatch.setattr(robotic, "_evaluate", observed)
    runs = []
    for threads in (1, 2):
        torch.set_num_threads(threads)
        runs.append(run_robotic(config, seed=0, method=method("finetune")).metrics)
        assert torch.get_num_threads() == threads  # restored
    assert set(seen) == {config.threads}
    pd.testing.assert_frame_equal(*runs, check_exact=True)


@pytest.mark.slow
def test_a_damaged_checkpoint_is_skipped_for_the_previous_one(
    cache: Path, tmp_path: Path, capfd: pytest.CaptureFixture
) -> None:
    config = RoboticConfig(**{**TINY, "steps": 300, "eval_every": 100})
    reference = run_robotic(config, seed=0, method=method("bc"), work_dir=tmp_path)
    newest = tmp_path / "checkpoints" / "200"
    model = newest / "model.zip"
    model.write_bytes(model.read_bytes()[:100])  # torn
    resumed = run_robotic(config, seed=0, method=method("bc"), work_dir=tmp_path)
    assert "checkpoints/200 is damaged (model.zip: 100 bytes" in capfd.readouterr().err
    pd.testing.assert_frame_equal(resumed.metrics, reference.metrics)


@pytest.mark.slow
def test_last_layers_fine_tuning_keeps_the_trunk_and_resumes_to_the_same_numbers(
    cache: Path, tmp_path: Path
) -> None:
    """VPT's adapter-style variant on TINY's network (one trunk layer, then the heads) with only
    the heads learning: the trunk's output stays π_pre's at every evaluation (CKA 1) and, as
    the pre-trained stage's head learns only on its own states (not reached in these steps),
    so does π_pre's policy there (KL 0), where fine-tuning the whole network moves both. A run
    continued from its last checkpoint (which must freeze the trunk again) ends with the
    uninterrupted run's metrics. A ``train_last`` beyond the actor's layers is refused."""
    config = RoboticConfig(**TINY)
    last = method("vpt-kl-last", train_last=1)
    reference = run_robotic(config, 0, last, work_dir=tmp_path)
    np.testing.assert_allclose(reference.metrics["cka/actor.layer1"], 1.0, atol=1e-6)
    assert (reference.metrics["kl_prior"] == 0).all()
    whole = run_robotic(config, 0, method("vpt-kl")).metrics
    assert whole["cka/actor.layer1"].iloc[-1] < 1 - 1e-6 and whole["kl_prior"].iloc[-1] > 0
    resumed = run_robotic(config, 0, last, work_dir=tmp_path)  # from its checkpoint at 150
    pd.testing.assert_frame_equal(resumed.metrics, reference.metrics)
    with pytest.raises(ConfigError, match=r"invalid train_last=3 for method 'vpt-kl-last'; "
                       r"valid: 1 \.\. 2 \(the actor's layers: depth=1"):  # fmt: skip
        run_robotic(config, 0, method("vpt-kl-last", train_last=3))


@pytest.mark.slow
def test_ppo_runs_every_regulariser_that_applies_and_resumes_to_the_same_numbers(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A PPO cell (BC pre-training of SB3's Gaussian MLP policy) with BC, EWC, L2 (on both
    paths), KL, and VPT's KL on the last layer alone: continued from its last checkpoint, each
    run ends with the metrics of the uninterrupted run; episodic memory is refused for an
    on-policy agent."""
    monkeypatch.setenv("FORGETTING_BENCH_CACHE", str(tmp_path / "cache"))  # its own artefact
    config = RoboticConfig(**{**TINY, "agent": "ppo", "steps": 256, "eval_every": 128,
                              "n_steps": 64})  # fmt: skip
    runs = (("bc", {}), ("ewc", {}), ("l2", {"critic_coef": 1.0}), ("kl", {}),
            ("vpt-kl-last", {"train_last": 1}))  # fmt: skip
    for name, params in runs:
        work_dir = tmp_path / name
        reference = run_robotic(config, 0, method(name, **params), work_dir=work_dir)
        assert sorted(int(p.name) for p in (work_dir / "checkpoints").iterdir()) == [0, 128]
        resumed = run_robotic(config, 0, method(name, **params), work_dir=work_dir)  # from 128
        pd.testing.assert_frame_equal(resumed.metrics, reference.metrics)
        assert {"cka/actor.layer1", "cka/critic.layer1"} <= set(reference.metrics)
        assert reference.metrics["kl_prior"].iloc[-1] > 0
    # The last run (vpt-kl-last) trained the output layer only: the hidden one is π_pre's.
    np.testing.assert_allclose(reference.metrics["cka/actor.layer1"], 1.0, atol=1e-6)
    with pytest.raises(ConfigError, match=r"method 'em' keeps .* needs an off-policy agent"):
        run_robotic(config, 0, method("em"))
    with pytest.raises(ConfigError, match="eval_every=150 for agent 'ppo'; valid: a multiple"):
        RoboticConfig(**{**TINY, "agent": "ppo", "n_steps": 100})


@pytest.mark.slow
def test_methods_share_the_pretrained_model_and_differ_in_training(cache: Path) -> None:
    config = RoboticConfig(**TINY)
    finetune = run_robotic(config, 0, method("finetune")).metrics
    again = run_robotic(config, 0, method("finetune")).metrics
    np.testing.assert_allclose(again["kl_prior"], finetune["kl_prior"])  # same seed, same run
    bc = run_robotic(config, 0, method("bc")).metrics
    assert bc.iloc[-1]["kl_prior"] < finetune.iloc[-1]["kl_prior"]  # BC holds the policy back
    em = run_robotic(config, 0, method("em")).metrics
    assert not np.allclose(em["kl_prior"], finetune["kl_prior"])
    scratch = run_robotic(config, 0, method("scratch")).metrics
    assert scratch.iloc[0]["kl_prior"] > 0  # a fresh network is not the pre-trained one
    assert len(_artefacts(cache)) == 1


@pytest.mark.slow
def test_the_report_compares_methods_and_moves_with_its_directory(tmp_path: Path) -> None:
    from forgetting_bench.report.build import build_report
    from forgetting_bench.runs.rundir import record_matrix

    params = ", ".join(f"{k} = {v!r}".replace("'", '"') for k, v in TINY.items())
    text = '[[experiment]]\ntestbed = "robotic"\nmethods = ["scratch", "finetune"]\nseeds = 2\n'
    cells = parse_matrix(text + f"params = {{ {params} }}\n", "robotic-tiny").cells()
    results = tmp_path / "results"
    outcome = run_cells(cells, results, ["test"], workers=2, progress=False)
    assert not outcome.failed and len(outcome.ran) == 4
    for cell in cells:
        assert RunDirectory(results, cell.run_id).metrics()["step"].tolist() == [0, 150, 300]
    page = build_report(results).read_text()
    for heading in (
        "## RoboticSequence",
        "### Forward transfer, whole sequence",
        "### Forward transfer per stage",
        "### Forgetting of the pre-trained stages",
    ):
        assert heading in page
    tables = results / "report" / "tables"
    table = (tables / "robotic_forward_transfer.csv").read_text()
    assert table.splitlines()[0] == "setting,scratch,finetune"
    # Scratch against itself: 0, or undefined (—) where neither has any success to compare.
    itself = table.splitlines()[1].split(",")[1]
    assert itself == "—" or itself.startswith('"0.00'), itself
    stages = (tables / "robotic_stage_transfer.csv").read_text().splitlines()
    assert len(stages) == 3 and "pick-place-v3 (pre-trained)" in stages[2]
    forgetting = (tables / "robotic_forgetting.csv").read_text().splitlines()
    assert len(forgetting) == 4 and "success right after pre-training" in forgetting[1]
    for name in ("curves", "transfer", "cka", "loglik_pca"):
        assert (results / "report" / "figures" / f"robotic_{name}_0.png").stat().st_size > 10_000
    assert "<table>" in (results / "report" / "report.html").read_text()
    assert str(tmp_path) not in page

    # A copy on another path reports the same, and a lost cell is named, the rest still reported.
    copy = tmp_path / "elsewhere" / "copy"
    shutil.copytree(results, copy, ignore=shutil.ignore_patterns("report"))
    record_matrix(copy, "test", "default", [{**c.to_dict(), "run_id": c.run_id} for c in cells])
    lost = cells[-1].run_id
    shutil.rmtree(copy / "cells" / lost)
    again = build_report(copy).read_text()
    assert "missing (listed in matrix.json, never started): 1" in again and lost in again
    assert (copy / "report" / "tables" / "robotic_forward_transfer.csv").is_file()
    assert str(tmp_path) not in again


@pytest.mark.slow
def test_seed_batched_cells_write_each_seed_s_run_directory_and_resume(
    cache: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Two seeds of BC as one batch through the executor (``seed_batch=2``): each seed's run
    directory is complete, as an unbatched cell's is. A batch killed after its seeds'
    checkpoints at 150 — seed 0's then lost — resumes both from 0 and ends with the same
    metrics as the uninterrupted batch. PTGM is not batched."""
    params = ", ".join(f"{k} = {v!r}".replace("'", '"') for k, v in TINY.items())
    text = '[[experiment]]\ntestbed = "robotic"\nmethods = ["bc"]\nseeds = 2\n'
    text += f"params = {{ {params} }}\n"
    cells = parse_matrix(text, "robotic-tiny").cells()
    results = tmp_path / "results"
    outcome = run_cells(cells, results, ["test"], progress=False, seed_batch=2)
    assert not outcome.failed and sorted(outcome.ran) == sorted(c.run_id for c in cells)
    reference = [RunDirectory(results, cell.run_id).metrics() for cell in cells]
    for metrics in reference:
        assert metrics["step"].tolist() == [0, 150, 300]
    assert not reference[0]["kl_prior"].equals(reference[1]["kl_prior"])  # two seeds, two runs

    config, bc = cells[0].config, cells[0].method_config
    dirs = [tmp_path / "again" / str(seed) for seed in (0, 1)]
    measure = robotic._Cell.measure

    def killed_at_300(cell, step: int) -> None:
        if step == 300:
            raise KeyboardInterrupt
        measure(cell, step)

    monkeypatch.setattr(robotic._Cell, "measure", killed_at_300)
    with pytest.raises(KeyboardInterrupt):
        robotic.run_robotic_seeds(config, [0, 1], bc, dirs)
    monkeypatch.setattr(robotic._Cell, "measure", measure)
    shutil.rmtree(dirs[0] / "checkpoints" / "150")
    resumed = robotic.run_robotic_seeds(config, [0, 1], bc, dirs)
    for metrics, result in zip(reference, resumed, strict=True):
        pd.testing.assert_frame_equal(result.metrics, metrics, check_dtype=False)
    assert not registry.testbeds["robotic"].batchable(config, method("ptgm"))
