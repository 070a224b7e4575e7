from __future__ import annotations

import math
import re
from pathlib import Path

import pytest

from forgetting_bench import registry
from forgetting_bench.errors import ConfigError, UnknownNameError
from forgetting_bench.experiment.matrix import Cell, load_matrix, parse_matrix, shipped_matrices

BASE = """
[[experiment]]
name = "a"
testbed = "apple"
methods = ["finetune", "scratch"]
seeds = 2
params.M = 10
grid.c = [0.3, 3.0]
"""


def test_expansion_is_the_cartesian_product_in_order() -> None:
    cells = parse_matrix(BASE, "m").cells()
    assert len(cells) == 2 * 2 * 2
    assert [(c.config.c, c.method, c.seed) for c in cells[:4]] == [
        (0.3, "finetune", 0),
        (0.3, "finetune", 1),
        (0.3, "scratch", 0),
        (0.3, "scratch", 1),
    ]
    assert all(c.config.M == 10 for c in cells)


def test_run_ids_are_deterministic_unique_and_readable() -> None:
    first = [c.run_id for c in parse_matrix(BASE, "m").cells()]
    again = [c.run_id for c in parse_matrix(BASE, "other-name").cells()]
    assert first == again
    assert len(set(first)) == len(first)
    assert first[0].startswith("apple-finetune-M10-c0.3-s0-")
    changed = parse_matrix(BASE.replace("params.M = 10", "params.M = 11"), "m").cells()
    assert not set(first) & {c.run_id for c in changed}


def test_cell_round_trips_through_its_dict() -> None:
    cell = parse_matrix(BASE, "m").cells()[3]
    assert Cell.from_dict(cell.to_dict()) == cell


def test_duplicate_cells_across_experiments_run_once() -> None:
    text = BASE + BASE.replace('name = "a"', 'name = "b"')
    assert len(parse_matrix(text, "m").cells()) == 8


def test_presets_override_seeds_and_params() -> None:
    text = (
        'default_preset = "full"\n'
        + BASE
        + """
[presets.full]
[presets.smoke]
seeds = [7]
params.apple = { finetune_episodes = 100 }
"""
    )
    matrix = parse_matrix(text, "m")
    assert {c.seed for c in matrix.cells()} == {0, 1}
    smoke = matrix.cells("smoke")
    assert {c.seed for c in smoke} == {7}
    assert {c.config.finetune_episodes for c in smoke} == {100}
    with pytest.raises(
        UnknownNameError, match="unknown preset of matrix 'm' 'nope'; known: full, smoke"
    ):
        matrix.cells("nope")


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[[experiment]\n", "malformed TOML in matrix 'm'"),
        ("x = 1\n" + BASE, "unknown key in matrix 'm' 'x'; known: default_preset, description"),
        ("", "matrix 'm' has no [[experiment]] tables"),
        (
            BASE.replace('"apple"', '"aple"'),
            "unknown testbed 'aple'; known: apple, babyai, gas, mdp, minigrid, montezuma, nethack, "
            "robotic",
        ),
        (
            BASE.replace('"scratch"', '"ewc"'),
            "testbed 'apple' does not run method 'ewc'; its methods: finetune, scratch",
        ),
        (
            BASE.replace("params.M", "params.MM"),
            "unknown key in params of matrix 'm', experiment 'a'",
        ),
        (BASE.replace("seeds = 2", "seeds = -1"), "seeds = -1; give a count >= 1"),
        (BASE.replace("seeds = 2", "seeds = [1, 1]"), "non-empty list of distinct seeds"),
        (
            BASE.replace("params.M = 10", "params.M = 0"),
            "experiment 'a': invalid M=0; valid: an integer >= 1",
        ),
        (BASE + "params.finetune_episodes = -5\n", "finetune_episodes"),
        (BASE.replace("grid.c = [0.3, 3.0]", "grid.c = []"), "grid.c must be a non-empty list"),
        (
            BASE.replace("params.M = 10", 'params.M = "ten"'),
            "invalid value 'ten' for 'params.M'; expected int",
        ),
        (
            BASE + "[presets.p]\nparams.apple = { c = 1.0 }\n",
            "preset overrides c, which experiment 'a' sweeps",
        ),
    ],
)
def test_bad_matrices_are_rejected_with_a_clear_message(text: str, message: str) -> None:
    with pytest.raises(ConfigError) as error:
        parse_matrix(text, "m")
    assert message in str(error.value)


def test_load_matrix_by_name_path_and_preset(tmp_path: Path) -> None:
    assert "toy" in shipped_matrices()
    matrix, preset = load_matrix("toy")
    assert (matrix.name, preset) == ("toy", "full")
    assert load_matrix("toy:smoke")[1] == "smoke"
    path = tmp_path / "mine.toml"
    path.write_text(BASE)
    matrix, preset = load_matrix(str(path))
    assert (matrix.name, preset) == ("mine", "default")
    with pytest.raises(UnknownNameError, match=r"unknown matrix 'tyo'; known: .*toy"):
        load_matrix("tyo")
    with pytest.raises(ConfigError, match="does not exist"):
        load_matrix(str(tmp_path / "absent.toml"))


def test_the_toy_matrix_covers_both_sweeps() -> None:
    matrix, _ = load_matrix("toy")
    cells = matrix.cells()
    apple = [c for c in cells if c.testbed == "apple"]
    assert {c.config.M for c in apple if c.config.c == 0.3} == {5, 10, 20, 30, 40, 50}
    assert {c.config.c for c in apple if c.config.M == 30} == {0.1, 0.3, 1.0, 3.0, 10.0}
    assert len({c.seed for c in apple}) == 20
    # (M = 30, c = 0.3) is in both sweeps and runs once per seed.
    assert len(apple) == (6 + 5 - 1) * 20
    assert {c.config.scenario for c in cells if c.testbed == "mdp"} == {
        "state-coverage",
        "imperfect-cloning",
    }


FPC_MATRICES = {  # FPC's Meta-World experiments (FPC App. D): matrix -> what it sweeps
    "main": (
        "method",
        {"scratch", "finetune", "l2", "ewc", "bc", "em", "kl", "mas", "agem", "packnet"},
    ),
    "prefix": ("sequence", {"prefix-1", "prefix-2", "prefix-3", "prefix-4"}),
    "network-size": ("width", {256, 512, 1024}),
    "bc-memory": ("bc.memory_size", {100, 1_000, 10_000}),  # a method's parameter
    "reset-last-layer": ("reset_last_layer", {"none", "actor+critic"}),
    "other-sequences": ("sequence", {"alt", "known-middle", "known-first"}),
}


@pytest.mark.parametrize("name", sorted(FPC_MATRICES))
def test_the_fpc_matrices_have_smoke_quick_and_paper_presets(name: str) -> None:
    matrix, default = load_matrix(name)
    # A bare `run NAME` must not start FPC's scale (140 cells x 2M steps for main).
    assert default == ("laptop" if name == "main" else "quick")
    assert {"smoke", "quick", "paper"} <= set(matrix.presets)
    key, swept = FPC_MATRICES[name]
    paper = matrix.cells("paper")
    method, _, parameter = key.rpartition(".")
    values = {
        c.method if key == "method" else c.method_params[parameter] if method
        else getattr(c.config, key)
        for c in paper
        if c.method == method or not method
    }  # fmt: skip
    assert values == swept
    assert {c.seed for c in paper} == set(range(20))
    assert all(c.config.steps == 2_000_000 for c in paper)
    assert any(c.method == "scratch" for c in paper)  # the forward-transfer baseline
    assert {c.seed for c in matrix.cells("quick")} == {0, 1, 2}
    assert all(c.config.steps <= 1_000 for c in matrix.cells("smoke"))


DURATION = re.compile(r"about (\d+) (?:seconds|minutes?) on 2 cores")


def test_preset_durations_are_worded_alike() -> None:
    """A duration is "about N minutes on 2 cores" (seconds for the toy smoke test) or absent."""
    for name in shipped_matrices():
        for preset in load_matrix(name)[0].presets.values():
            text = DURATION.sub("", preset.description)
            assert not re.search(r"minute|hour|\bsecond", text), (name, preset.description)


def test_the_ptgm_matrices_compare_on_one_play_data_and_ablate_each_part() -> None:
    comparison, default = load_matrix("ptgm")
    assert default == "laptop" and {"smoke", "laptop", "paper"} <= set(comparison.presets)
    laptop = comparison.cells("laptop")
    assert {c.method for c in laptop} == {"scratch", "finetune", "bc", "ptgm"}
    assert {c.seed for c in laptop} == {0, 1, 2}
    # Every method of a seed learns from one play data (and so BC-finetune is PTGM's baseline).
    assert {(c.config.pretrain, c.config.pretrain_episodes) for c in laptop} == {
        ("play+critic", 100)
    }
    assert {c.config.sequence for c in laptop} == {"drawer-close-push-wall"}
    ablations, _ = load_matrix("ptgm-ablations")
    cells = [c for c in ablations.cells("laptop") if c.method == "ptgm"]
    varied = {
        (name, value)
        for c in cells
        for name, value in c.method_params.items()
        if value != registry.methods["ptgm"].parameters()[name].default
    }
    assert varied == {
        ("n_clusters", 10), ("n_clusters", 100), ("k", 10), ("k", 50), ("clustering", False),
        ("prior", False), ("init", "fresh"), ("reward_scale", 0.005), ("kl_coef", 0.01),
        ("kl_coef", 0.5),
    }  # fmt: skip
    # The default cell of two experiments runs once; the KL-weight sweep is PPO's (PTGM Fig. 3).
    assert len(cells) == 9 * 3 + 3 * 3
    assert {c.method_params["kl_coef"] for c in cells if c.config.agent == "ppo"} == {
        0.01, 0.05, 0.5
    }  # fmt: skip
    for matrix in (comparison, ablations):
        assert all(c.config.steps <= 1_000 for c in matrix.cells("smoke"))


def test_the_vpt_matrices_fine_tune_one_foundation_and_decay_rho_over_the_run() -> None:
    """SAC and PPO, one VPT foundation per seed (30 labelled episodes), the variants of VPT's
    fine-tuning (the last layers with and without the KL; with SAC, α = 0 without the KL) and
    kickstarting; ρ falls to 1/e of ρ_0 over each preset's run."""
    methods = {"scratch", "finetune", "finetune-last", "vpt-kl", "vpt-kl-last", "kl"}
    for name, agent, pretrain in (("vpt", "sac", "vpt+critic"), ("vpt-ppo", "ppo", "vpt")):
        matrix, default = load_matrix(name)
        assert default == "laptop" and {"smoke", "laptop", "paper"} <= set(matrix.presets)
        for preset in ("laptop", "paper"):
            cells = matrix.cells(preset)
            # PPO's entropy coefficient is 0: finetune-alpha0 would be finetune.
            alpha0 = {"finetune-alpha0"} if agent == "sac" else set()
            assert {c.method for c in cells} == methods | alpha0
            assert {(c.config.agent, c.config.pretrain, c.config.pretrain_labelled_episodes)
                    for c in cells} == {(agent, pretrain, 30)}  # fmt: skip
            for cell in cells:
                if cell.method.startswith("vpt-kl"):
                    decayed = cell.method_params["decay"] ** cell.config.steps
                    assert decayed == pytest.approx(math.exp(-1), rel=0.05)
        assert {c.seed for c in matrix.cells("laptop")} == {0, 1, 2}
