"""Table 5 of the paper from a training sweep (``python -m lmc_kornia.train +sweep=table5``).

A sweep directory holds one run directory per variant and seed (``<task_name>/seed<seed>``, at
any depth), each with Hydra's ``.hydra/config.yaml``, ``lmc_refiner.pt`` (the run's best
checkpoint, threshold tuned on validation) and ``summary.json`` (written last: the run finished).
:func:`sweep_runs` finds them; the evaluation command scores every weight on the same pairs;
:func:`ablation_table` reduces the per-run metrics to per-variant means and seed spreads and
:func:`orderings` checks the paper's orderings against them; :func:`ablation_markdown` writes it.
"""

from __future__ import annotations

import json
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

#: the paper's Table 5 (YFCC100M, AUC@5/10/20 in %), by the variant's experiment name
PAPER_TABLE5: dict[str, tuple[float, float, float]] = {
    "ablation_baseline": (29.38, 48.00, 64.86),
    "ablation_cr": (32.72, 51.66, 69.49),
    "ablation_full": (34.62, 53.86, 70.53),
    "ablation_ke16": (32.58, 51.72, 69.51),
    "ablation_ke64": (34.71, 53.79, 70.63),
}
#: rows in the paper's order (ablation_full is k_e = 32); other task names follow, sorted
ORDER = (
    "ablation_baseline",
    "ablation_cr",
    "ablation_full",
    "ablation_ke16",
    "ablation_ke32",
    "ablation_ke64",
    "ablation_solve",
)
#: the paper's claims: (lower, higher) pairs, and pairs it calls about equal
PAPER_ORDER = (
    ("ablation_baseline", "ablation_cr", "<"),
    ("ablation_cr", "ablation_full", "<"),
    ("ablation_ke16", "ablation_full", "<"),
    ("ablation_full", "ablation_ke64", "≈"),
)
METRICS = ("auc@5", "auc@10", "auc@20", "f1")


@dataclass(frozen=True)
class SweepRun:
    """One finished run of a sweep."""

    variant: str  # the run's task_name (the experiment, e.g. ablation_full)
    seed: int
    path: Path
    summary: dict[str, Any]

    @property
    def key(self) -> str:
        return f"{self.variant}/seed{self.seed}"

    @property
    def weight(self) -> Path:
        return self.path / "lmc_refiner.pt"


def sweep_runs(sweep_dir: str | Path) -> tuple[list[SweepRun], list[str]]:
    """The finished runs under ``sweep_dir`` and the run directories that did not finish.

    Raises:
        ValueError: when the folder is missing, holds no finished run, or two runs share a
            variant and seed.
    """
    root = Path(sweep_dir)
    if not root.is_dir():
        raise ValueError(
            f"sweep_dir={root} is not a folder (the sweep's hydra.sweep.dir, e.g. outputs/table5)"
        )
    runs: dict[str, SweepRun] = {}
    unfinished: list[str] = []
    for cfg_file in sorted(root.rglob(".hydra/config.yaml")):
        run = cfg_file.parent.parent
        summary = run / "summary.json"
        if not summary.is_file() or not (run / "lmc_refiner.pt").is_file():
            unfinished.append(str(run))
            continue
        cfg = yaml.safe_load(cfg_file.read_text()) or {}  # the run's composed config, as Hydra saved it
        if "task_name" not in cfg or "seed" not in cfg:
            raise ValueError(f"{cfg_file}: no task_name or seed (not a training run's config)")
        item = SweepRun(str(cfg["task_name"]), int(cfg["seed"]), run, json.loads(summary.read_text()))
        if item.key in runs:
            raise ValueError(f"sweep_dir={root}: two runs of {item.key}: {runs[item.key].path} and {run}")
        runs[item.key] = item
    if not runs:
        extra = f"; unfinished: {unfinished}" if unfinished else ""
        raise ValueError(f"sweep_dir={root} holds no finished run (summary.json and lmc_refiner.pt){extra}")
    order = {v: i for i, v in enumerate(ORDER)}
    ranked = sorted(runs.values(), key=lambda r: (order.get(r.variant, len(order)), r.variant, r.seed))
    return ranked, unfinished


def run_facts(run: SweepRun, params: int) -> dict[str, Any]:
    """Parameters, training seconds per step (all legs) and the CR-Layers' learned η of a run."""
    s = run.summary
    steps = int(s.get("global_step") or 0)
    secs = s.get("train_time_s", s.get("wall_time_s"))
    etas = s.get("etas") or {}  # {parameter name: η} of the CR-Layers
    return {
        "params": params,
        "steps": steps,
        "s_per_step": float(secs) / steps if secs and steps else None,
        "etas": [float(e) for e in (etas.values() if isinstance(etas, dict) else etas)],
    }


def _stats(values: list[float]) -> dict[str, Any]:
    a = np.asarray(values, dtype=float)
    return {"mean": float(a.mean()), "spread": float(a.max() - a.min()), "seeds": [float(v) for v in a]}


def ablation_table(per_run: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """Per variant: for each set and metric the mean over seeds and the spread (max − min).

    Args:
        per_run: rows ``{"variant", "seed", "facts": run_facts(...), "sets": {set: {metric: v}}}``.

    Returns:
        ``{variant: {"seeds": [...], "params", "s_per_step", "eta_mean", "sets": {set: {metric:
        {"mean", "spread", "seeds"}}}}}`` in :data:`ORDER`.
    """
    by: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for row in per_run:
        by[row["variant"]].append(row)
    out: dict[str, dict[str, Any]] = {}
    for variant, rows in by.items():
        sets: dict[str, dict[str, Any]] = {}
        for name in rows[0]["sets"]:
            sets[name] = {
                m: _stats([r["sets"][name][m] for r in rows])
                for m in METRICS
                if all(r["sets"][name].get(m) is not None for r in rows)
            }
        sps = [r["facts"]["s_per_step"] for r in rows if r["facts"]["s_per_step"]]
        etas = [e for r in rows for e in r["facts"]["etas"]]
        out[variant] = {
            "seeds": [r["seed"] for r in rows],
            "params": rows[0]["facts"]["params"],
            "steps": rows[0]["facts"]["steps"],
            "s_per_step": float(np.mean(sps)) if sps else None,
            "eta_mean": float(np.mean(etas)) if etas else None,
            "sets": sets,
        }
    order = {v: i for i, v in enumerate(ORDER)}
    return dict(sorted(out.items(), key=lambda kv: (order.get(kv[0], len(order)), kv[0])))


def orderings(table: dict[str, dict[str, Any]], metric: str = "auc@10") -> dict[str, list[dict[str, Any]]]:
    """The paper's orderings (:data:`PAPER_ORDER`) on each set: the difference of the means and
    whether it is larger than the seeds' spread (the mean of the two variants' spreads).

    A ``<`` claim holds when higher − lower > spread, is ``within spread`` when |diff| ≤ spread
    and ``reversed`` otherwise; an ``≈`` claim holds when |diff| ≤ spread.
    """
    sets = sorted({s for v in table.values() for s in v["sets"]})
    out: dict[str, list[dict[str, Any]]] = {}
    for name in sets:
        rows = []
        for lo, hi, rel in PAPER_ORDER:
            a = table.get(lo, {}).get("sets", {}).get(name, {}).get(metric)
            b = table.get(hi, {}).get("sets", {}).get(name, {}).get(metric)
            if a is None or b is None:
                continue
            diff, spread = b["mean"] - a["mean"], (a["spread"] + b["spread"]) / 2
            if rel == "≈":
                verdict = "holds" if abs(diff) <= spread else "differs"
            else:
                verdict = (
                    "holds" if diff > spread else ("within spread" if abs(diff) <= spread else "reversed")
                )
            rows.append({"claim": f"{lo} {rel} {hi}", "diff": diff, "spread": spread, "verdict": verdict})
        out[name] = rows
    return out


def _cell(stat: dict[str, Any] | None) -> str:
    if stat is None:
        return "n/a"
    if len(stat["seeds"]) == 1:  # no spread to show
        return f"{100 * stat['mean']:.1f}"
    return f"{100 * stat['mean']:.1f} ± {50 * stat['spread']:.1f}"


def ablation_markdown(
    table: dict[str, dict[str, Any]],
    reference: dict[str, dict[str, float]],
    checks: dict[str, list[dict[str, Any]]],
) -> str:
    """The table as markdown: per set, AUC@5/10/20 and F1 (×100, mean ± half the seeds' range)
    beside the paper's YFCC100M numbers; then parameters, s/step and η; then the orderings."""
    short = {v: v.removeprefix("ablation_") for v in table}
    lines: list[str] = []
    sets = list(next(iter(table.values()))["sets"])
    for name in sets:
        lines += [
            f"### {name}",
            "",
            "| variant | seeds | AUC@5 | AUC@10 | AUC@20 | F1 | paper (YFCC) AUC@5/10/20 |",
            "|---|---|---|---|---|---|---|",
        ]
        for v, row in table.items():
            s = row["sets"].get(name, {})
            paper = "/".join(f"{x:.2f}" for x in PAPER_TABLE5[v]) if v in PAPER_TABLE5 else ""
            cells = " | ".join(_cell(s.get(m)) for m in METRICS)
            lines.append(f"| {short[v]} | {len(row['seeds'])} | {cells} | {paper} |")
        ref = reference.get(name)
        if ref:
            cells = " | ".join(f"{100 * ref[m]:.1f}" if ref.get(m) is not None else "n/a" for m in METRICS)
            lines.append(f"| RANSAC on every match | | {cells} | |")
        lines.append("")
    lines += [
        "### cost",
        "",
        "| variant | parameters | steps | s/step (training) | mean η of the CR-Layers |",
    ]
    lines.append("|---|---|---|---|---|")
    for v, row in table.items():
        sps = f"{row['s_per_step']:.3f}" if row["s_per_step"] else "n/a"
        eta = f"{row['eta_mean']:.2f}" if row["eta_mean"] is not None else "no CR-Layer"
        lines.append(f"| {short[v]} | {row['params']:,} | {row['steps']} | {sps} | {eta} |")
    lines += ["", "### the paper's orderings (AUC@10)", ""]
    if not any(checks.values()):
        lines.append("No two of these variants are compared by a claim of the paper.")
        return "\n".join(lines) + "\n"
    lines += ["| set | claim | diff | seed spread | verdict |", "|---|---|---|---|---|"]
    for name, rows in checks.items():
        for c in rows:
            claim = " ".join(short.get(w, w) for w in c["claim"].split())
            lines.append(
                f"| {name} | {claim} | {100 * c['diff']:+.1f} | {100 * c['spread']:.1f} | {c['verdict']} |"
            )
    return "\n".join(lines) + "\n"
