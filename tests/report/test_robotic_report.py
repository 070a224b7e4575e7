"""The RoboticSequence part of the report, from fake run directories (nothing is run)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pandas as pd
import pytest
from fake_cells import (
    legacy_config,
    robotic_config,
    robotic_metrics,
    robotic_summary,
    seal,
    write_cell,
)

from forgetting_bench.cli import main
from forgetting_bench.errors import RunDirectoryError
from forgetting_bench.experiment.matrix import load_matrix
from forgetting_bench.report.build import build_report
from forgetting_bench.report.results import load_results
from forgetting_bench.runs.rundir import CELLS, METRICS
from forgetting_bench.testbeds.robotic import report as robotic
from forgetting_bench.testbeds.robotic.report import find_settings, success_panels
from forgetting_bench.testbeds.robotic.sequences import load_sequence

LEVEL = {"scratch": 0.4, "finetune": 0.8, "bc": 0.6}
"""Final success of each method's fake runs (a linear climb from 0: AUC = level / 2)."""


def _write(results: Path, run_id: str, config: dict, level: float, **kwargs) -> Path:
    sequence = config.get("resolved", {}).get("sequence")
    if sequence is None:  # a cell from before cells recorded it: it ran today's
        sequence = vars(load_sequence(config["params"]["sequence"]))
    stages, pretrained = tuple(sequence["stages"]), tuple(sequence["pretrained"])
    metrics = kwargs.pop("metrics", robotic_metrics(level, len(stages)))
    summary = robotic_summary(level, stages, pretrained)
    return write_cell(results, run_id, config, metrics, summary, **kwargs)


def _matrix_cells(results: Path, spec: str) -> list[str]:
    """Fake cells of every cell of the shipped matrix ``spec``, each method at its LEVEL."""
    matrix, preset = load_matrix(spec)
    cells = matrix.cells(preset)
    for cell in cells:
        _write(results, cell.run_id, cell.to_dict(), LEVEL[cell.method])
    return [c.run_id for c in cells]


def _table(results: Path, name: str) -> pd.DataFrame:
    path = results / "report" / "tables" / f"{name}.csv"
    return pd.read_csv(path, dtype=str, keep_default_na=False)


def _warnings(page: str) -> str:
    """The robotic section's head, up to its first subsection: where its warnings are."""
    return page.split("## RoboticSequence", 1)[1].split("### ", 1)[0]


def _main_cells(results: Path, methods=("scratch", "finetune"), seeds=(0, 1), **params) -> None:
    for method in methods:
        for seed in seeds:
            config = robotic_config(method, seed, **params)
            _write(results, f"robotic-{method}-s{seed}", config, LEVEL[method])


# Item 3: whole-sequence success is FPC's fraction of stages solved; all-solved is shown beside.


def test_whole_sequence_transfer_is_on_the_fraction_of_stages_solved_with_all_solved_beside(
    tmp_path: Path,
) -> None:
    _main_cells(tmp_path)
    build_report(tmp_path, figures=False)
    table = _table(tmp_path, "robotic_forward_transfer").set_index("setting")
    # AUCs: success 0.4 vs scratch 0.2 -> (0.4 - 0.2) / 0.8; all-solved 0.2 vs 0.1 -> 0.1 / 0.9.
    assert table.loc["main · stages solved / N (FPC)", "finetune"] == "0.25 [0.25, 0.25]"
    assert table.loc["main · all stages solved", "finetune"] == "0.11 [0.11, 0.11]"
    assert table.loc["main · stages solved / N (FPC)", "scratch"] == "0.00 [0.00, 0.00]"
    results = load_results(tmp_path)
    panels = success_panels(results, find_settings(results)[0])
    assert list(panels)[:2] == [
        "whole sequence: stages solved / N (FPC)",
        "whole sequence: all stages solved",
    ]
    assert panels["whole sequence: stages solved / N (FPC)"]["mean"].max() == pytest.approx(0.8)


# Item 5: every setting is paired with its scratch reference explicitly.


def test_reset_last_layer_settings_share_the_one_scratch_reference(tmp_path: Path) -> None:
    _matrix_cells(tmp_path, "reset-last-layer:smoke")
    settings = {s.name: s for s in find_settings(load_results(tmp_path))}
    assert set(settings) == {"reset_last_layer=none", "reset_last_layer=actor+critic"}
    reset = settings["reset_last_layer=actor+critic"].reference
    assert reset is not None and reset.setting == "reset_last_layer=none"
    assert reset.differs == ("reset_last_layer",)
    assert settings["reset_last_layer=actor+critic"].compared.keys() == {
        "scratch (reference)", "finetune", "bc"
    }  # fmt: skip

    page = build_report(tmp_path).read_text()
    table = _table(tmp_path, "robotic_forward_transfer").set_index("setting")
    for setting in settings:
        assert table.loc[f"{setting} · stages solved / N (FPC)", "finetune"] == "0.25"
        assert table.loc[f"{setting} · stages solved / N (FPC)", "bc"] == "0.12"  # 0.1 / 0.8
    references = _table(tmp_path, "robotic_references").set_index("setting")
    assert references.loc["reset_last_layer=none"].iloc[0].startswith("its own scratch runs")
    assert "the scratch runs of `reset_last_layer=none`" in page
    assert "differ only in reset_last_layer" in page
    assert "no scratch reference" not in page
    assert (tmp_path / "report" / "figures" / "robotic_transfer_1.png").is_file()


SMOKE = {"sequence": "hammer-push-wall", "steps": 400, "eval_every": 200}
"""The parameters of the ``smoke`` presets that name settings apart (the sequence's stages)."""


def test_bc_memory_settings_of_old_cells_are_paired_and_one_without_a_reference_is_named(
    tmp_path: Path,
) -> None:
    # bc-memory:smoke as cells wrote it before methods had parameters: BC's memory a parameter
    # of the testbed (the matrix's grid.memory), so each memory is a setting of its own.
    for method, memories in (("bc", (100, 1_000, 10_000)), ("scratch", (10_000,)),
                             ("finetune", (10_000,))):  # fmt: skip
        for memory in memories:
            config = legacy_config(method, 0, memory, **SMOKE)
            _write(tmp_path, f"robotic-{method}-memory{memory}", config, LEVEL[method])
    other = legacy_config("bc", 0, 100, **SMOKE | {"steps": 800})  # no scratch at 800 steps
    _write(tmp_path, "robotic-bc-800-steps", other, LEVEL["bc"])

    settings = {s.name: s for s in find_settings(load_results(tmp_path))}
    for memory in (100, 1000):
        reference = settings[f"steps=400, memory={memory}"].reference
        assert reference.setting == "steps=400, memory=10000" and reference.differs == ("memory",)
    assert settings["steps=800, memory=100"].reference is None
    assert all(s.labels == ("bc",) for n, s in settings.items() if n != "steps=400, memory=10000")

    page = build_report(tmp_path, figures=False).read_text()
    table = _table(tmp_path, "robotic_forward_transfer").set_index("setting")
    assert table.loc["steps=400, memory=100 · stages solved / N (FPC)", "bc"] == "0.12"
    assert table.loc["steps=800, memory=100 · stages solved / N (FPC)", "bc"] == "—"  # not dropped
    assert table.loc["steps=800, memory=100 · stages solved / N (FPC)", "finetune"] == ""
    stages = _table(tmp_path, "robotic_stage_transfer").set_index("setting")
    assert stages.loc["steps=800, memory=100 · hammer-v3", "bc"] == "—"
    assert "robotic settings without a scratch reference: 1" in page
    assert "`steps=800, memory=100`" in _warnings(page)  # named in the section's warnings
    references = _table(tmp_path, "robotic_references").set_index("setting")
    assert references.loc["steps=800, memory=100"].iloc[0].startswith("**none**")


def test_a_grid_over_a_method_parameter_is_one_setting_with_a_label_per_value(
    tmp_path: Path,
) -> None:
    # bc-memory:smoke as the matrix is now: grid.bc = { memory_size = [...] }.
    run_ids = _matrix_cells(tmp_path, "bc-memory:smoke")
    results = load_results(tmp_path)
    bc = results.runs[results.runs["method"] == "bc"]
    assert sorted(bc["method_param.memory_size"]) == [100, 1_000, 10_000]
    assert results.runs[results.runs["method"] != "bc"]["method_param.memory_size"].isna().all()
    (setting,) = find_settings(results)
    labels = [f"bc (memory_size={m})" for m in (100, 1000, 10000)]
    assert setting.labels == ("scratch", "finetune", *labels)
    assert setting.reference.setting == setting.name  # its own scratch runs

    build_report(tmp_path, figures=False)
    table = _table(tmp_path, "robotic_forward_transfer").set_index("setting")
    assert list(table.columns) == ["scratch", "finetune", *labels]
    for label in labels:
        assert table.loc["hammer-push-wall · stages solved / N (FPC)", label] == "0.12"
    forgetting = _table(tmp_path, "robotic_forgetting")
    assert list(forgetting.columns) == ["setting", "scratch", "finetune", *labels]

    # A method parameter that is the same for all of a method's runs in a setting is not shown.
    config = results.configs[run_ids[0]]
    alone = {**config, "params": {**config["params"], "steps": 800}}
    _write(tmp_path, "robotic-bc-800-steps", alone, LEVEL["bc"])
    settings = {s.name: s for s in find_settings(load_results(tmp_path))}
    assert settings["steps=400"].labels == setting.labels
    assert settings["steps=800"].labels == ("bc",)


def test_the_page_has_a_section_for_each_testbed_with_cells_and_names_the_cells_of_others(
    tmp_path: Path,
) -> None:
    _main_cells(tmp_path, seeds=(0,))
    foreign = {"testbed": "elsewhere", "method": "finetune", "seed": 0, "params": {}}
    write_cell(tmp_path, "elsewhere-0", foreign, pd.DataFrame({"step": [0, 1], "x": [0.0, 1.0]}))
    page = build_report(tmp_path, figures=False).read_text()
    assert [line for line in page.splitlines() if line.startswith("## ")] == [
        "## RoboticSequence (FPC §3)"
    ]
    status = page.split("## ")[0]
    assert "- complete cells: 3" in status
    assert "1 cells of testbed `elsewhere`, which has no report section" in status


# Item 14: stage names from each cell's recorded sequence; mixed provenance is warned about.


def test_stages_come_from_the_sequence_each_cell_recorded(tmp_path: Path) -> None:
    recorded = {"name": "main", "version": 7, "stages": ["reach-v3", "push-v3"],
                "pretrained": ["push-v3"]}  # fmt: skip
    for method in ("scratch", "finetune"):
        config = robotic_config(method, 0) | {"resolved": {"sequence": recorded}}
        _write(tmp_path, f"recorded-{method}", config, LEVEL[method])
        legacy = robotic_config(method, 0)
        del legacy["resolved"]  # written before cells recorded their sequence
        _write(tmp_path, f"legacy-{method}", legacy, LEVEL[method])

    page = build_report(tmp_path, figures=False).read_text()
    stages = _table(tmp_path, "robotic_stage_transfer")["setting"].tolist()
    assert stages[:2] == [
        "sequence=main (version 1) · hammer-v3",
        "sequence=main (version 1) · push-v3",
    ]
    assert stages[4:] == [
        "sequence=main (version 7) · reach-v3",
        "sequence=main (version 7) · push-v3 (pre-trained)",
    ]
    warnings = _warnings(page)
    assert "2 cells ran sequence `main` without recording it" in warnings
    assert "today's `sequences/main.toml` (version 1)" in warnings


def test_a_cell_whose_sequence_cannot_be_read_is_left_out_and_named_in_the_section(
    tmp_path: Path,
) -> None:
    _main_cells(tmp_path, seeds=(0,))
    torn = robotic_config("finetune", 1) | {"resolved": {"sequence": {"name": "main"}}}
    write_cell(tmp_path, "torn-sequence", torn, robotic_metrics(0.8))
    (setting,) = find_settings(load_results(tmp_path))
    assert "torn-sequence" not in set(setting.runs["run_id"])
    assert (
        "- warning: cell `torn-sequence` left out of the robotic numbers: config.json: "
        "resolved.sequence is malformed (KeyError: 'version')"
    ) in _warnings(build_report(tmp_path, figures=False).read_text())


def test_a_cell_that_recorded_its_sequence_is_a_reference_for_one_that_did_not(
    tmp_path: Path,
) -> None:
    _write(tmp_path, "scratch", robotic_config("scratch", 0), LEVEL["scratch"])
    legacy = robotic_config("finetune", 0, reset_last_layer="actor")
    del legacy["resolved"]  # the same sequence, read from today's file
    _write(tmp_path, "finetune", legacy, LEVEL["finetune"])
    settings = {s.name: s for s in find_settings(load_results(tmp_path))}
    assert settings["reset_last_layer=actor"].reference.setting == "reset_last_layer=none"


def test_cells_from_different_commits_or_code_are_warned_about(tmp_path: Path) -> None:
    for seed, commit, code in ((0, "abc123", "c1"), (1, "abc123", "c1"), (2, "def456+dirty", "c2")):
        _write(tmp_path, f"cell-{seed}", robotic_config("scratch", seed), 0.4,
               system={"git_commit": commit, "code": code})  # fmt: skip
    status = build_report(tmp_path, figures=False).read_text().split("## ")[0]
    assert "2 different git commits: `abc123` (2 cells), `def456+dirty` (1 cells)" in status
    assert "2 different code fingerprints: `c1` (2 cells), `c2` (1 cells)" in status

    same = tmp_path / "same"
    _main_cells(same)
    assert "different" not in build_report(same, figures=False).read_text().split("## ")[0]


# Items 18 and 19: broken cells are listed with the reason, bad output places are one line.


def test_broken_cells_are_listed_with_the_reason_and_left_out_of_the_numbers(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    _main_cells(tmp_path)
    good = robotic_metrics(0.8).to_csv(index=False)
    write_cell(tmp_path, "garbage", robotic_config("finetune", 7), "hello world\nnot, a csv\n")
    write_cell(tmp_path, "not-object", [1, 2, 3], good)
    write_cell(tmp_path, "text-column", robotic_config("finetune", 8), good + "300,oops\n")
    torn = write_cell(tmp_path, "torn", robotic_config("finetune", 9), good)
    (torn / METRICS).write_text(good[: len(good) - 7])  # cut mid-row after COMPLETE
    resealed = write_cell(tmp_path, "torn-resealed", robotic_config("finetune", 10), good)
    (resealed / METRICS).write_text(good[:-2])  # every field there, the last number cut short
    seal(resealed)  # the checksum agrees: the cut must be seen in the file itself
    odd = write_cell(tmp_path, "bad-steps", robotic_config("finetune", 11), good)
    (odd / METRICS).write_text(good.replace("\n100,", "\n300,", 1))
    seal(odd)

    assert main(["report", str(tmp_path)]) == 0
    page = (tmp_path / "report" / "report.md").read_text()
    status = page.split("## ")[0]
    assert "- complete cells: 4" in status
    assert "broken (marked complete, but files damaged or unreadable): 6" in status
    for run_id, reason in {
        "garbage": "metrics.csv does not start with a header whose first column is step",
        "not-object": "config.json is not a cell record",
        "text-column": "metrics.csv is truncated or malformed (line 5 is not a whole row)",
        "torn": "metrics.csv: ",  # the manifest's size/checksum line
        "torn-resealed": "metrics.csv is truncated or malformed (its last line",
        "bad-steps": "metrics.csv: steps are not increasing",
    }.items():
        assert f"- `{run_id}`: {reason}" in status
    text = good.replace("0.4,", "zero,", 1)
    write_cell(tmp_path, "words", robotic_config("finetune", 12), text)
    assert "metrics.csv column 'success' holds text" in load_results(tmp_path).broken["words"]
    # The numbers are those of the four good cells alone.
    table = _table(tmp_path, "robotic_forward_transfer").set_index("setting")
    assert table.loc["main · stages solved / N (FPC)", "finetune"] == "0.25 [0.25, 0.25]"


@pytest.mark.parametrize("where", ["file", "under-a-file", "not-a-report", "results"])
def test_a_bad_output_place_is_one_line_and_exit_2(
    tmp_path: Path, where: str, capsys: pytest.CaptureFixture[str]
) -> None:
    results = tmp_path / "results"
    _main_cells(results, seeds=(0,))
    (tmp_path / "file").write_text("not a directory")
    (tmp_path / "not-a-report").mkdir()
    (tmp_path / "not-a-report" / "thesis.tex").write_text("precious")
    out = {"file": tmp_path / "file", "under-a-file": tmp_path / "file" / "report",
           "not-a-report": tmp_path / "not-a-report", "results": results}[where]  # fmt: skip
    before = sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*"))

    with pytest.raises(RunDirectoryError, match=f"cannot write the report to {out}: "):
        build_report(results, out, figures=False)
    assert main(["report", str(results), "--out", str(out)]) == 2
    error = capsys.readouterr().err
    assert error.count("\n") == 1 and "Traceback" not in error
    assert sorted(p.relative_to(tmp_path) for p in tmp_path.rglob("*")) == before


def _snapshot(directory: Path) -> dict[str, bytes]:
    return {str(p.relative_to(directory)): p.read_bytes() for p in directory.rglob("*")
            if p.is_file()}  # fmt: skip


def test_a_failed_build_leaves_the_earlier_report_whole_and_no_staging(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Built without figures: what a failed build leaves does not depend on them."""
    results = tmp_path / "results"
    _main_cells(results)

    def boom(*args, **kwargs):
        raise RuntimeError("boom")

    with monkeypatch.context() as patch:  # the first build fails: no report at all
        patch.setattr(robotic, "cka_curves", boom)  # mid-section, tables written
        with pytest.raises(RuntimeError, match="boom"):
            build_report(results, figures=False)
    assert sorted(p.name for p in results.iterdir()) == [CELLS]

    build_report(results, figures=False)
    (results / "report" / "stale.txt").write_text("from an older report")
    earlier = _snapshot(results / "report")
    _main_cells(results, methods=("bc",))  # the next report has a bc column everywhere
    with monkeypatch.context() as patch:
        patch.setattr(robotic, "cka_curves", boom)  # mid-section, tables written
        with pytest.raises(RuntimeError, match="boom"):
            build_report(results, figures=False)
    assert _snapshot(results / "report") == earlier
    assert sorted(p.name for p in results.iterdir()) == [CELLS, "report"]

    build_report(results, figures=False)  # a whole new report replaces the earlier one entirely
    assert not (results / "report" / "stale.txt").exists()
    assert "bc" in _table(results, "robotic_forward_transfer").columns
    shutil.rmtree(results / "report")


def test_without_any_scratch_run_the_report_says_why_there_is_no_forward_transfer(
    tmp_path: Path,
) -> None:
    _main_cells(tmp_path, methods=("finetune", "bc"))  # the README's main job: FT against BC
    page = build_report(tmp_path, figures=False).read_text()
    assert "No setting has a `scratch` reference" in page
    assert "robotic settings without a scratch reference: 1 — " in _warnings(page)
    assert not (tmp_path / "report" / "tables" / "robotic_forward_transfer.csv").exists()
    assert (tmp_path / "report" / "tables" / "robotic_forgetting.csv").is_file()


def test_ablations_of_several_parameters_are_labelled_by_what_differs_from_the_default(
    tmp_path: Path,
) -> None:
    run_ids = _matrix_cells(tmp_path, "bc-memory:smoke")
    results = load_results(tmp_path)
    (config,) = [
        results.configs[r] for r in run_ids
        if results.configs[r].get("method_params", {}).get("memory_size") == 10_000  # default
    ]  # fmt: skip
    for name, params in (("coef", {"coef": 0.5}), ("both", {"coef": 0.5, "memory_size": 100})):
        changed = {**config, "method_params": {**config["method_params"], **params}}
        _write(tmp_path, f"robotic-bc-{name}", changed, LEVEL["bc"])
    (setting,) = find_settings(load_results(tmp_path))
    assert setting.labels[:2] == ("scratch", "finetune")
    assert set(setting.labels[2:]) == {
        "bc", "bc (memory_size=100)", "bc (memory_size=1000)", "bc (coef=0.5)",
        "bc (coef=0.5, memory_size=100)",
    }  # fmt: skip


def test_cells_differing_only_in_what_their_pretraining_does_not_read_are_one_setting(
    tmp_path: Path,
) -> None:
    # Cells run before VPT's early stopping lack its two parameters; a bc+critic cell does not
    # read them, so the old and the new are one setting. A VPT foundation reads them.
    for method, seed in (("scratch", 0), ("scratch", 1), ("finetune", 0), ("finetune", 1)):
        old = robotic_config(method, seed, pretrain="bc+critic", **SMOKE)
        for key in ("pretrain_patience", "pretrain_max_epochs"):
            del old["params"][key]
        _write(tmp_path, f"robotic-{method}-s{seed}-old", old, LEVEL[method])
    for seed in (0, 1):
        new = robotic_config("bc", seed, pretrain="bc+critic", **SMOKE)
        _write(tmp_path, f"robotic-bc-s{seed}", new, LEVEL["bc"])
    (setting,) = find_settings(load_results(tmp_path))
    assert setting.name == "hammer-push-wall" and setting.labels == ("scratch", "finetune", "bc")

    for patience in (20, 5):
        vpt = robotic_config("finetune", 0, pretrain="vpt", pretrain_patience=patience, **SMOKE)
        _write(tmp_path, f"robotic-vpt-patience{patience}", vpt, LEVEL["finetune"])
    names = {s.name for s in find_settings(load_results(tmp_path))}
    assert names == {"pretrain=bc+critic", "pretrain=vpt, pretrain_patience=20",
                     "pretrain=vpt, pretrain_patience=5"}  # fmt: skip
