"""Numbers behind the RoboticSequence tables and figures (computing only; the page is
:mod:`~forgetting_bench.testbeds.robotic.section`, the plotting
:mod:`~forgetting_bench.testbeds.robotic.figures`).

A *setting* is a set of complete ``robotic`` runs that share every parameter and the recorded
task sequence: methods are compared within a setting. A method is shown there under its *label*:
its name, with the method parameters (``config.json``'s ``method_params``) that vary among its
runs in the setting, so that a grid over one keeps its cells apart (``bc (memory_size=100)``);
where several vary (ablations), only those off the method's default (``ptgm (prior=False)``, and
``ptgm`` for the defaults).
A setting's forward-transfer *reference* is paired explicitly: the ``scratch`` runs on the same
sequence that differ from the setting only in parameters a scratch run does not depend on
(``SCRATCH_IGNORES`` of :mod:`forgetting_bench.testbeds.robotic.run`, e.g. ``reset_last_layer``,
or the ``coef`` and ``memory`` that cells recorded as parameters before methods had their own)
— its own scratch runs when it has them (FPC App. D: FT = (AUC − AUC_b) / (1 − AUC_b), AUC_b the
mean AUC of the reference runs). A setting without one keeps its rows, with no number. Every
table is tidy (``mean, low, high``: mean over seeds with its 90% percentile bootstrap interval;
its ``method`` column holds the labels) until :func:`forgetting_bench.report.tables.interval_table`
pivots it into FPC's shape.
"""

from __future__ import annotations

import dataclasses
import json
import re
from collections import Counter
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from forgetting_bench import registry
from forgetting_bench.errors import ForgettingBenchError, RunDirectoryError
from forgetting_bench.metrics.aggregates import iqm, performance_profile, probability_of_improvement
from forgetting_bench.metrics.bootstrap import (
    bootstrap_ci,
    mean_difference,
    transfer_difference_interval,
    transfer_interval,
)
from forgetting_bench.metrics.power import minimum_detectable_difference
from forgetting_bench.metrics.transfer import auc, forward_transfer
from forgetting_bench.report.results import Results
from forgetting_bench.report.tables import interval_row, nan_row
from forgetting_bench.runs.rundir import CONFIG, RunDirectory
from forgetting_bench.testbeds.robotic.run import SCRATCH_IGNORES, setting_params
from forgetting_bench.testbeds.robotic.sequences import TaskSequence, load_sequence

WHOLE_SEQUENCE = {
    "success": "stages solved / N (FPC)",
    "all_solved": "all stages solved",
}
"""The whole sequence's success quantities (``metrics.csv`` columns) and their row labels: FPC's
(the fraction of the stages solved, mean over episodes) and the stricter every-stage-solved."""

ORDER = {"scratch": 0, "finetune": 1}
"""Methods shown first, in this order; the others follow by name."""


@dataclass(frozen=True)
class Reference:
    """The scratch runs a setting's forward transfer is measured against."""

    setting: str
    """The setting they belong to (the setting itself when it has scratch runs)."""
    run_ids: tuple[str, ...]
    differs: tuple[str, ...]
    """The parameters in which they differ from the setting (all in ``SCRATCH_IGNORES``)."""


@dataclass(frozen=True)
class Setting:
    """The runs of one parameter combination and sequence, all methods and seeds."""

    name: str
    runs: pd.DataFrame
    """Its rows of :attr:`Results.runs`, with a ``label`` column (see ``labels``)."""
    sequence: TaskSequence
    """The sequence the runs recorded (``config.json``'s ``resolved.sequence``)."""
    params: dict[str, Any]
    labels: tuple[str, ...]
    """What its runs are compared as, in order (``scratch``, ``finetune``, then by name): each
    method's name, with the method parameters that vary among its runs here."""
    reference: Reference | None = None

    def run_ids(self, label: str) -> list[str]:
        return self.runs[self.runs["label"] == label].sort_values("seed")["run_id"].tolist()

    @property
    def scratch_ids(self) -> list[str]:
        """Its ``scratch`` runs (whatever their labels)."""
        scratch = self.runs[self.runs["method"] == "scratch"]
        return scratch.sort_values("seed")["run_id"].tolist()

    @property
    def compared(self) -> dict[str, list[str]]:
        """Curve label -> run ids: every label, and the reference's scratch runs when they
        come from another setting."""
        compared = {label: self.run_ids(label) for label in self.labels}
        if self.reference is not None and not self.scratch_ids:
            compared = {"scratch (reference)": list(self.reference.run_ids), **compared}
        return compared


@dataclass(frozen=True)
class Sequences:
    """The task sequence each complete robotic cell ran, read from its ``config.json``."""

    of: dict[str, TaskSequence]
    """run id -> the sequence it recorded (``resolved.sequence``), or for a cell written before
    cells recorded it, today's sequence of the same name."""
    notes: list[str]
    """Warnings for the report: cells whose sequence is today's rather than recorded, cells left
    out because their sequence cannot be read."""


def read_sequences(results: Results) -> Sequences:
    """The sequences of the complete robotic cells of ``results``."""
    runs = results.of("robotic")
    of, left_out, fallback = {}, [], Counter()
    for run_id in runs["run_id"] if len(runs) else []:
        try:
            sequence, recorded = _sequence(results.configs[run_id])
        except ValueError as error:
            left_out.append(f"cell `{run_id}` left out of the robotic numbers: {error}")
            continue
        of[run_id] = sequence
        if not recorded:
            fallback[(sequence.name, sequence.version)] += 1
    notes = [
        f"{count} cells ran sequence `{name}` without recording it (written before cells "
        f"recorded their resolved sequence): their stages are taken from today's "
        f"`sequences/{name}.toml` (version {version}), which may not be what they ran"
        for (name, version), count in sorted(fallback.items())
    ]
    return Sequences(of, notes + left_out)


def _sequence(config: dict[str, Any]) -> tuple[TaskSequence, bool]:
    """The sequence a cell ran and whether it recorded it (``resolved.sequence`` of its
    ``config.json``); today's sequence file of the same name for cells that did not.
    :class:`ValueError` with the reason if neither can be read."""
    resolved = config.get("resolved")
    recorded = resolved.get("sequence") if isinstance(resolved, dict) else None
    if recorded is not None:
        try:
            return TaskSequence(
                str(recorded["name"]), int(recorded["version"]), "",
                tuple(map(str, recorded["stages"])), tuple(map(str, recorded["pretrained"])),
            ), True  # fmt: skip
        except (KeyError, TypeError, ValueError) as error:
            raise ValueError(
                f"{CONFIG}: resolved.sequence is malformed ({type(error).__name__}: {error})"
            ) from None
    name = config["params"].get("sequence")
    if name is None:
        raise ValueError(f"{CONFIG} records no sequence, neither resolved nor by name")
    try:
        return load_sequence(str(name)), False
    except ForgettingBenchError as error:
        raise ValueError(
            f"{CONFIG} records no resolved sequence, and today's sequences do not have it: {error}"
        ) from None


def _sequence_key(sequence: TaskSequence) -> tuple:
    """What identifies a sequence (not its description, which recorded sequences leave out)."""
    return sequence.name, sequence.version, sequence.stages, sequence.pretrained


def _sort_key(values: list[Any]) -> list[tuple[int, Any]]:
    return [(0, v) if isinstance(v, int | float) else (1, str(v)) for v in values]


def _varying(records: list[dict[str, Any]], present: bool = False) -> list[str]:
    """The keys, in order of appearance, whose values are not the same in every record (with
    ``present``: in every record that has the key)."""
    keys = dict.fromkeys(k for record in records for k in record)
    return [
        k for k in keys
        if len({json.dumps(r.get(k)) for r in records if not present or k in r}) > 1
    ]  # fmt: skip


def _names(described: list[dict[str, Any]], varying: list[str]) -> list[str]:
    """Each record's ``k=v`` of the ``varying`` keys it has."""
    return [", ".join(f"{k}={s[k]}" for k in varying if k in s) for s in described]


def find_settings(results: Results) -> list[Setting]:
    """The settings of the complete robotic runs, each paired with its reference (runs whose
    sequence cannot be read are left out: :func:`read_sequences` says which). Runs are one
    setting when their parameters differ only in those that do not apply to them
    (:func:`~.run.setting_params`)."""
    sequences = read_sequences(results).of
    runs = results.of("robotic")
    groups: dict[str, list[str]] = {}
    params = {run_id: setting_params(results.configs[run_id]["params"]) for run_id in sequences}
    for run_id in sequences:
        key = json.dumps([params[run_id], _sequence_key(sequences[run_id])], sort_keys=True)
        groups.setdefault(key, []).append(run_id)
    members = [(params[ids[0]], sequences[ids[0]], ids) for ids in groups.values()]
    described = [dict(params) for params, _, _ in members]
    for shown, (_, sequence, _) in zip(described, members, strict=True):
        if len({_sequence_key(q) for _, q, _ in members if q.name == sequence.name}) > 1:
            shown["sequence"] = f"{sequence.name} (version {sequence.version})"
    # Named by the parameters whose values differ where they apply (VPT's among VPT's cells),
    # or, where that names two settings alike, by every one that differs.
    varying = _varying(described, present=True)
    names = _names(described, varying)
    if len(set(names)) < len(names):
        varying = _varying(described)
        names = _names(described, varying)
    settings = []
    for name, (params, sequence, ids) in zip(names, members, strict=True):
        label = name or sequence.name
        labelled, labels = _labelled(runs[runs["run_id"].isin(ids)], results)
        settings.append(Setting(label, labelled, sequence, params, labels))
    settings.sort(key=lambda s: _sort_key([s.params.get(k) for k in varying]))
    return [dataclasses.replace(s, reference=_reference(s, settings)) for s in settings]


def _labelled(runs: pd.DataFrame, results: Results) -> tuple[pd.DataFrame, tuple[str, ...]]:
    """``runs`` with each one's label (its method, and the method parameters that vary among the
    runs of that method: ``bc (memory_size=100)``; where several vary, only those off the
    method's default, ``ptgm (prior=False)`` and ``ptgm`` for the defaults), and the labels in
    order."""
    labels: dict[str, str] = {}
    order: dict[str, tuple] = {}
    for method, group in runs.groupby("method"):
        params = {r: results.configs[r].get("method_params", {}) for r in group["run_id"]}
        varying = _varying(list(params.values()))
        # One swept parameter is always shown; of several (ablations), those off the default.
        defaults = _defaults(str(method)) if len(varying) > 1 else {}
        for run_id, values in params.items():
            shown = ", ".join(
                f"{k}={values.get(k)}"
                for k in varying
                if k not in defaults or values.get(k) != defaults[k]
            )
            labels[run_id] = f"{method} ({shown})" if shown else str(method)
            key = _sort_key([values.get(k) for k in varying])
            # The defaults first, then by how many parameters are off them, then by value.
            off = sum(k in defaults and values.get(k) != defaults[k] for k in varying)
            order[labels[run_id]] = (ORDER.get(str(method), len(ORDER)), str(method), off, key)
    return runs.assign(label=runs["run_id"].map(labels)), tuple(sorted(order, key=order.get))


def _defaults(method: str) -> dict[str, Any]:
    """The registered method's parameter defaults (none for a method not registered here, a
    plugin's say: then every varying parameter is shown)."""
    if method not in registry.methods:
        return {}
    return {name: p.default for name, p in registry.methods[method].parameters().items()}


def _reference(setting: Setting, settings: list[Setting]) -> Reference | None:
    """The scratch runs ``setting`` is measured against: of the settings with scratch runs on
    the same sequence that differ from it only in ``SCRATCH_IGNORES``, the one that differs in
    the fewest parameters (itself if it has scratch runs), ties broken by name."""
    candidates = []
    for other in settings:
        same = _sequence_key(other.sequence) == _sequence_key(setting.sequence)
        if not other.scratch_ids or not same:
            continue
        names = setting.params.keys() | other.params.keys()
        differs = tuple(sorted(k for k in names if setting.params.get(k) != other.params.get(k)))
        if set(differs) <= SCRATCH_IGNORES:
            candidates.append((len(differs), other.name, other, differs))
    if not candidates:
        return None
    _, name, other, differs = min(candidates, key=lambda c: c[:2])
    return Reference(name, tuple(other.scratch_ids), differs)


def reference_table(settings: list[Setting]) -> pd.DataFrame:
    """One row per setting: which scratch runs its forward transfer is measured against."""
    rows = []
    for setting in settings:
        ref = setting.reference
        if ref is None:
            text = (
                "**none**: no scratch run on this sequence differs from it only in "
                + ", ".join(sorted(SCRATCH_IGNORES))
                + " — no forward transfer"
            )
        elif ref.setting == setting.name:
            text = f"its own scratch runs ({len(ref.run_ids)} seeds)"
        else:
            text = (
                f"the scratch runs of `{ref.setting}` ({len(ref.run_ids)} seeds; they differ only "
                f"in {', '.join(ref.differs)}, which a scratch run does not depend on)"
            )
        rows.append({"setting": setting.name, "forward-transfer reference": text})
    return pd.DataFrame(rows)


def curves(results: Results, setting: Setting, metric: str, seed: int = 0) -> pd.DataFrame:
    """Tidy ``method, step, mean, low, high`` of ``metric`` over seeds (90% bootstrap), for
    every curve of :attr:`Setting.compared` whose runs recorded it (none: an empty frame). A
    curve is of the runs that share its most common evaluation steps; :func:`curve_notes` names
    the runs left out."""
    rows = []
    for method, run_ids in setting.compared.items():
        steps, kept, _ = _aligned(results, run_ids, metric)
        if not kept:
            continue
        stacked = np.stack([results.metrics(r)[metric].to_numpy(float) for r in kept])
        iv = bootstrap_ci(stacked, seed=seed)
        rows.append(pd.DataFrame({"method": method, "step": steps, "mean": iv.estimate,
                                  "low": iv.low, "high": iv.high}))  # fmt: skip
    return pd.concat(rows, ignore_index=True) if rows else pd.DataFrame()


def _aligned(
    results: Results, run_ids: list[str], metric: str
) -> tuple[np.ndarray, list[str], dict[str, str]]:
    """The evaluation steps of a curve, the runs it averages and run id -> why it leaves out
    the others: of the runs that recorded ``metric``, those whose steps are the most common
    (ties: the first run's, in seed order) make the curve; a run of other steps, or without the
    metric while others have it, is left out."""
    recorded = [r for r in run_ids if metric in results.metrics(r)]
    if not recorded:
        return np.array([]), [], {}
    grids = {r: tuple(results.metrics(r)["step"].to_numpy().tolist()) for r in recorded}
    counts = Counter(grids.values())
    common = max(counts, key=lambda g: (counts[g], -list(grids.values()).index(g)))
    kept = [r for r in recorded if grids[r] == common]
    dropped = {r: f"it did not record `{metric}`" for r in run_ids if r not in grids}
    dropped |= {
        r: f"its evaluation steps ({len(grids[r])} rows to step {grids[r][-1]:,}) differ from "
        f"the other runs' ({len(common)} rows to step {common[-1]:,})"
        for r in recorded
        if grids[r] != common
    }
    return np.asarray(common), kept, dropped


def curve_notes(results: Results, setting: Setting, metrics: list[str]) -> list[str]:
    """One line per run that a curve of ``metrics`` leaves out (:func:`curves`), and why; each
    run's AUC, over its own evaluation steps, is in the tables all the same."""
    notes = [
        f"`{label}`'s run `{run_id}` is left out of the curves: {why} (its AUCs, over its own "
        "evaluation steps, are in the tables)"
        for metric in metrics
        for label, run_ids in setting.compared.items()
        for run_id, why in _aligned(results, run_ids, metric)[2].items()
    ]
    return list(dict.fromkeys(notes))


def success_panels(results: Results, setting: Setting) -> dict[str, pd.DataFrame]:
    """:func:`curves` of the whole sequence's success quantities (:data:`WHOLE_SEQUENCE`) and of
    every stage's own, by panel title (:func:`panel_metrics`)."""
    return {
        title: curves(results, setting, metric)
        for title, metric in panel_metrics(results, setting).items()
    }


def panel_metrics(results: Results, setting: Setting) -> dict[str, str]:
    """Panel title -> ``metrics.csv`` column of :func:`success_panels`: the whole sequence's
    quantities every run recorded, then every stage's own success."""
    recorded = set.intersection(*(set(results.metrics(r)) for r in setting.runs["run_id"]))
    panels = {
        f"whole sequence: {label}": metric
        for metric, label in WHOLE_SEQUENCE.items()
        if metric in recorded
    }
    return panels | {
        f"stage {k}: {stage}": f"stage{k}" for k, stage in enumerate(setting.sequence.stages)
    }


def transfer_table(
    results: Results, settings: list[Setting], metric: str = "success", seed: int = 0
) -> pd.DataFrame:
    """Tidy ``setting, method, seeds, mean, low, high, reference``: forward transfer of
    ``metric``'s mean AUC against the reference's, with a two-sample bootstrap interval (the
    method's and the reference's seeds resampled independently, as Continual World's forward
    transfer does, Wołczyk et al. 2021: :func:`~forgetting_bench.metrics.bootstrap.
    transfer_interval`). NaN numbers (shown as "—") for a setting without a reference, and
    where both AUCs are 0 (neither learned: the ratio says nothing)."""
    rows = []
    for setting in settings:
        ref = setting.reference
        reference = _aucs(results, list(ref.run_ids), metric) if ref is not None else None
        for label in setting.labels:
            values = _aucs(results, setting.run_ids(label), metric)
            rows.append({
                "setting": setting.name, "method": label, "seeds": len(values),
                **_transfer(values, reference, seed),
                "reference": ref.setting if ref is not None else None,
            })  # fmt: skip
    return pd.DataFrame(rows)


def _transfer(values: np.ndarray, reference: np.ndarray | None, seed: int) -> dict[str, float]:
    """``mean, low, high`` of the forward transfer of AUCs ``values[seed]`` against
    ``reference[seed]`` (two-sample bootstrap); NaN without a reference or a value."""
    if reference is None:
        return nan_row()
    return interval_row(transfer_interval, values, reference, seed=seed)


def _interval(values: np.ndarray, seed: int) -> dict[str, float]:
    """``mean, low, high`` of ``values[seed]`` (90% bootstrap); NaN unless every value is finite
    (a missing reference or summary value leaves a gap, not a mean of the rest)."""
    return interval_row(bootstrap_ci, values, seed=seed)


def _aucs(results: Results, run_ids: list[str], metric: str) -> np.ndarray:
    """``(len(run_ids),)`` each run's AUC of ``metric`` (NaN where it did not record it)."""
    return np.array([_auc(results, r, metric) for r in run_ids], dtype=float)


def _auc(results: Results, run_id: str, metric: str) -> float:
    metrics = results.metrics(run_id)
    return float(auc(metrics["step"], metrics[metric])) if metric in metrics else np.nan


def sequence_transfer_table(
    results: Results, settings: list[Setting], seed: int = 0
) -> pd.DataFrame:
    """:func:`transfer_table` of each whole-sequence quantity (:data:`WHOLE_SEQUENCE`), two rows
    per setting labelled ``setting · quantity``, with a ``quantity`` column (the metric)."""
    tables = []
    for setting in settings:
        for metric, label in WHOLE_SEQUENCE.items():
            table = transfer_table(results, [setting], metric, seed)
            tables.append(table.assign(setting=f"{setting.name} · {label}", quantity=metric))
    return pd.concat(tables, ignore_index=True) if tables else pd.DataFrame()


def stage_transfer_table(results: Results, settings: list[Setting], seed: int = 0) -> pd.DataFrame:
    """:func:`transfer_table` of every stage's own success (FPC Table 5's shape), with a
    ``stage`` column; the rows of a setting are labelled ``setting · stage``."""
    tables = []
    for setting in settings:
        for k, stage in enumerate(setting.sequence.stages):
            table = transfer_table(results, [setting], f"stage{k}", seed)
            label = f"{setting.name} · {stage}" + (" (pre-trained)" if stage in
                                                   setting.sequence.pretrained else "")  # fmt: skip
            tables.append(table.assign(setting=label, stage=stage))
    return pd.concat(tables, ignore_index=True) if tables else pd.DataFrame()


FORGETTING = {
    "reference": "success right after pre-training",
    "mean": "mean success over fine-tuning",
    "max_drop": "largest drop below the reference",
}
"""The per-stage summary keys of the forgetting table, and what each row shows."""


def forgetting_table(results: Results, settings: list[Setting], seed: int = 0) -> pd.DataFrame:
    """Tidy ``setting, method, mean, low, high`` of each pre-trained stage's forgetting summary
    (:data:`FORGETTING`), one row label per ``setting · stage · key``."""
    rows = []
    for setting in settings:
        for k, stage in enumerate(setting.sequence.stages):
            if stage not in setting.sequence.pretrained:
                continue
            for key, shows in FORGETTING.items():
                column = f"summary.stage{k}_{key}"
                for label in setting.labels:
                    runs = setting.runs[setting.runs["label"] == label]
                    values = runs[column] if column in runs else np.full(len(runs), np.nan)
                    rows.append({
                        "setting": f"{setting.name} · {stage} · {shows}", "method": label,
                        **_interval(np.asarray(values, float), seed),
                    })  # fmt: skip
    return pd.DataFrame(rows)


BASELINE = "finetune"
"""The method every other is compared with in the headline (FPC's fine-tuning)."""

MEAN, VERSUS, MDE, IQM, POI = (
    "mean",
    f"mean − {BASELINE}",
    "smallest detectable difference",
    "IQM",
    f"P(> {BASELINE})",
)
"""The headline's statistics (:func:`headline`'s ``statistic`` column)."""


@dataclass(frozen=True)
class Measure:
    """A per-seed summary the headline compares the methods of a setting on."""

    name: str
    values: dict[str, np.ndarray]
    """label -> its value per run, in :meth:`Setting.run_ids` order (NaN where missing)."""
    auc: dict[str, np.ndarray] | None = None
    """For forward transfer: label -> the runs' AUCs (``values`` are these against the mean of
    ``reference_auc``, per seed)."""
    reference_auc: np.ndarray | None = None
    """For forward transfer: the reference's AUC per run."""


def measures(results: Results, setting: Setting) -> list[Measure]:
    """The headline's measures (FPC's question, Wołczyk, Cupiał et al. 2024: what forgetting
    costs the whole task, and whether the pre-trained skill is kept): the whole sequence's
    forward transfer (FPC's fraction of stages solved; with a reference), and each pre-trained
    stage's retention, its mean success over fine-tuning (``summary.json``'s
    ``stage<k>_mean``)."""
    found = []
    ref = setting.reference
    if ref is not None:
        reference = _aucs(results, list(ref.run_ids), "success")
        aucs = {
            label: _aucs(results, setting.run_ids(label), "success") for label in setting.labels
        }
        found.append(Measure(
            f"forward transfer, {WHOLE_SEQUENCE['success']}",
            {label: _per_seed_transfer(a, reference) for label, a in aucs.items()},
            aucs, reference,
        ))  # fmt: skip
    for k, stage in enumerate(setting.sequence.stages):
        if stage in setting.sequence.pretrained:
            column = f"summary.stage{k}_mean"
            values = {label: _summary(setting, label, column) for label in setting.labels}
            found.append(Measure(f"retention of {stage}: mean success over fine-tuning", values))
    return found


def _per_seed_transfer(aucs: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Each run's forward transfer against the reference's mean AUC (NaN where both are 0)."""
    return forward_transfer(aucs, np.mean(reference), zero_is_undefined=True)


def _summary(setting: Setting, label: str, column: str) -> np.ndarray:
    """``column`` of the runs of ``label`` in seed order (NaN where a run lacks it)."""
    runs = setting.runs[setting.runs["label"] == label].sort_values("seed")
    return np.asarray(runs[column] if column in runs else np.full(len(runs), np.nan), float)


def headline(results: Results, setting: Setting, seed: int = 0) -> pd.DataFrame:
    """Tidy ``measure, statistic, method, seeds, mean, low, high`` of every :func:`measures`
    of ``setting``, with 90% intervals, ``statistic`` one of:

    - :data:`MEAN`: the mean over seeds (forward transfer's two-sample, the others one-sample
      bootstrap);
    - :data:`VERSUS`: the method's mean minus fine-tuning's, two-sample bootstrap (three-sample
      for forward transfer: the method's, fine-tuning's and the reference's seeds);
    - :data:`MDE`: the smallest difference from fine-tuning the seeds could detect
      (:func:`~forgetting_bench.metrics.power.minimum_detectable_difference`; no interval);
    - :data:`IQM` and :data:`POI`: rliable's interquartile mean and probability of improvement
      over fine-tuning (Agarwal et al. 2021), stratified-bootstrap intervals.

    The comparisons with fine-tuning are for the methods other than ``scratch`` and
    ``finetune``, and only where the setting has ``finetune`` runs; a measure with a missing
    value (a run without it) has NaN numbers.
    """
    rows = []
    for measure in measures(results, setting):
        for label in setting.labels:
            values = measure.values[label]
            row = {"measure": measure.name, "method": label, "seeds": len(values)}
            rows.append({**row, "statistic": MEAN, **_mean(measure, label, seed)})
            rows.append({**row, "statistic": IQM, **interval_row(iqm, values, seed=seed)})
            if label in (BASELINE, "scratch") or BASELINE not in measure.values:
                continue
            other = measure.values[BASELINE]
            rows.append({**row, "statistic": VERSUS, **_versus(measure, label, seed)})
            mde = minimum_detectable_difference(values, other)
            finite = np.isfinite(values).all() and np.isfinite(other).all()
            rows.append({**row, "statistic": MDE, "mean": mde if finite else np.nan,
                         "low": np.nan, "high": np.nan})  # fmt: skip
            poi = interval_row(probability_of_improvement, values, other, seed=seed)
            rows.append({**row, "statistic": POI, **poi})
    return pd.DataFrame(rows)


def _mean(measure: Measure, label: str, seed: int) -> dict[str, float]:
    if measure.auc is not None:
        return _transfer(measure.auc[label], measure.reference_auc, seed)
    return _interval(measure.values[label], seed)


def _versus(measure: Measure, label: str, seed: int) -> dict[str, float]:
    """The method's mean minus fine-tuning's, with its two- (or three-) sample interval."""
    if measure.auc is not None:
        samples = (measure.auc[label], measure.auc[BASELINE], measure.reference_auc)
        return interval_row(transfer_difference_interval, *samples, seed=seed)
    return interval_row(mean_difference, measure.values[label], measure.values[BASELINE], seed=seed)


def seed_counts(setting: Setting) -> dict[str, int]:
    """label -> how many runs (seeds) it has in ``setting``, and ``scratch (reference)`` ->
    the reference's when it comes from another setting (:attr:`Setting.compared`)."""
    return {label: len(ids) for label, ids in setting.compared.items()}


def profiles(results: Results, setting: Setting, n_thresholds: int = 51) -> pd.DataFrame:
    """Tidy ``measure, method, threshold, mean, low, high``: each measure's performance profile
    per method (the fraction of its runs above each threshold, rliable's score distribution,
    Agarwal et al. 2021), with stratified-bootstrap intervals; the thresholds span the
    measure's values over every method. Measures with a missing value are left out."""
    rows = []
    for measure in measures(results, setting):
        every = np.concatenate(list(measure.values.values()))
        if not np.isfinite(every).all():
            continue
        thresholds = np.linspace(every.min(), every.max(), n_thresholds)
        if every.min() == every.max():
            thresholds = every.min() + np.linspace(-0.5, 0.5, n_thresholds)
        for label, values in measure.values.items():
            iv = performance_profile(values, thresholds)
            rows.append(pd.DataFrame({"measure": measure.name, "method": label,
                                      "threshold": thresholds, "mean": iv.estimate,
                                      "low": iv.low, "high": iv.high}))  # fmt: skip
    return pd.concat(rows, ignore_index=True) if rows else pd.DataFrame()


def per_seed_table(results: Results, settings: list[Setting]) -> pd.DataFrame:
    """One row per run of every setting: ``setting, method`` (its label), ``seed, run_id``,
    the ``stages`` of its sequence, and its value of every summary measure the report states,
    so that a later run can be compared seed by seed:

    - ``auc.<q>``: AUC of ``q`` over fine-tuning, for the whole sequence's quantities
      (:data:`WHOLE_SEQUENCE`) and each stage's own success ``stage<k>``;
    - ``reference_auc.<q>``: the mean AUC of the setting's reference (empty without one);
    - ``forward_transfer.<q>``: ``(auc − reference_auc) / (1 − reference_auc)``, empty where
      both are 0 or there is no reference;
    - for each pre-trained stage k, ``retention.stage<k>`` (mean success over fine-tuning),
      ``start.stage<k>`` (success right after pre-training) and ``max_drop.stage<k>``.
    """
    rows = []
    for setting in settings:
        ref = setting.reference
        quantities = [*WHOLE_SEQUENCE, *(f"stage{k}" for k in range(len(setting.sequence.stages)))]
        references = {
            q: float(np.mean(_aucs(results, list(ref.run_ids), q))) if ref is not None else np.nan
            for q in quantities
        }
        for _, run in setting.runs.sort_values(
            ["label", "seed"], key=_label_order(setting)
        ).iterrows():
            row = {"setting": setting.name, "method": run["label"], "seed": run["seed"],
                   "run_id": run["run_id"], "stages": ", ".join(setting.sequence.stages),
                   "reference": ref.setting if ref is not None else ""}  # fmt: skip
            for q in quantities:
                value = _auc(results, run["run_id"], q)
                row[f"auc.{q}"] = value
                row[f"reference_auc.{q}"] = references[q]
                row[f"forward_transfer.{q}"] = float(
                    forward_transfer(value, references[q], zero_is_undefined=True)
                )
            for k, stage in enumerate(setting.sequence.stages):
                if stage in setting.sequence.pretrained:
                    for key, name in (("mean", "retention"), ("reference", "start"),
                                      ("max_drop", "max_drop")):  # fmt: skip
                        row[f"{name}.stage{k}"] = run.get(f"summary.stage{k}_{key}", np.nan)
            rows.append(row)
    return pd.DataFrame(rows)


def _label_order(setting: Setting):
    """A ``sort_values`` key putting the labels in the setting's order, seeds by number."""
    order = {label: i for i, label in enumerate(setting.labels)}
    return lambda column: column.map(order) if column.name == "label" else column


def cka_curves(results: Results, setting: Setting) -> pd.DataFrame:
    """Tidy ``method, network, layer, step, cka`` (``method`` a label of the setting): linear
    CKA against the pre-trained networks, mean over seeds, for every recorded layer.
    ``cka/<network>.layer<j>`` is trunk layer j, ``cka/<network>.head<k>`` stage k's head
    (labelled with the stage's name); ``network`` is ``actor``, ``critic.qf0``, ``critic.qf1``."""
    rows = []
    for label in setting.labels:
        tables = [results.metrics(r) for r in setting.run_ids(label)]
        mean = pd.concat(tables).groupby("step").mean(numeric_only=True)
        for column in (c for c in mean.columns if c.startswith("cka/")):
            network, layer = _cka_layer(column, setting.sequence)
            curve = {"step": mean.index, "cka": mean[column].to_numpy()}
            rows.append(
                pd.DataFrame({"method": label, "network": network, "layer": layer, **curve})
            )
    return pd.concat(rows, ignore_index=True) if rows else pd.DataFrame()


def _cka_layer(column: str, sequence: TaskSequence) -> tuple[str, str]:
    """``cka/critic.qf0.layer1`` -> ``("critic.qf0", "layer1")``; a head gets its stage's name."""
    named = re.fullmatch(r"cka/(.+)\.(layer\d+|head(\d+))", column)
    if named is None:  # a column of another shape: the network is its first part
        network, _, layer = column.removeprefix("cka/").partition(".")
        return network, layer
    network, layer, head = named.groups()
    if head is not None and int(head) < len(sequence.stages):
        layer = f"{layer} ({sequence.stages[int(head)]})"
    return network, layer


@dataclass(frozen=True)
class LoglikScatter:
    """FPC Fig. 4: the probe states in 2-D (PCA) and each one's log-likelihood per method (label
    of the setting) and chosen evaluation step."""

    points: np.ndarray
    """``(n, 2)`` the probe states' first two principal components."""
    explained: tuple[float, float]
    """The fraction of the states' variance each component explains."""
    steps: list[int]
    loglik: dict[str, np.ndarray]
    """label -> ``(len(steps), n)`` log-likelihood of π_pre's action at each state."""


def pca_2d(x: np.ndarray) -> tuple[np.ndarray, tuple[float, float]]:
    """The first two principal components of the (centred) rows of ``x`` and the fraction of
    the variance each explains. Not standardised: the states are positions in metres and
    similar units, and standardising would blow up near-constant features.

    >>> points, explained = pca_2d(np.array([[0.0, 1, 5], [2, 1, 5], [4, 1, 5]]))
    >>> np.abs(points[:, 0]).round(6).tolist(), explained  # a component's sign is arbitrary
    ([2.0, 0.0, 2.0], (1.0, 0.0))
    """
    x = np.asarray(x, float)
    u, s, _ = np.linalg.svd(x - x.mean(axis=0), full_matrices=False)
    variance = np.pad(s**2 / max(np.sum(s**2), 1e-300), (0, 2))[:2]
    points = np.zeros((len(x), 2))
    k = min(2, len(s))
    points[:, :k] = (u * s)[:, :k]
    return points, (float(variance[0]), float(variance[1]))


def loglik_scatter(
    results: Results, setting: Setting, n_steps: int = 4, key: str = "prior_loglik"
) -> LoglikScatter | None:
    """The scatter of the lowest seed every label shares, at ``n_steps`` evaluation points spread
    evenly from the first to the last; None if no run recorded per-state probes."""
    seeds = set.intersection(*(set(g["seed"]) for _, g in setting.runs.groupby("label")))
    if not seeds:
        return None
    seed = min(seeds)
    runs = setting.runs[setting.runs["seed"] == seed]
    arrays, steps = {}, None
    for label in setting.labels:
        run_id = runs[runs["label"] == label]["run_id"].iloc[0]
        try:
            arrays[label] = RunDirectory(results.root, run_id).arrays()
        except RunDirectoryError:
            return None
        if key not in arrays[label]:
            return None
        steps = results.metrics(run_id)["step"].to_numpy()
    assert steps is not None
    chosen = sorted(
        set(np.linspace(0, len(steps) - 1, min(n_steps, len(steps))).round().astype(int))
    )
    points, explained = pca_2d(next(iter(arrays.values()))["probe_observations"])
    return LoglikScatter(
        points, explained, [int(steps[i]) for i in chosen],
        {label: a[key][chosen] for label, a in arrays.items()},
    )  # fmt: skip
