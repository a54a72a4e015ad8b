"""``python -m lmc_kornia.evaluate`` (or ``lmc-eval``): every pruner on the same matches.

A thin command: it composes ``conf/eval.yaml``, builds the input records (``pairs_file=`` images
with features and matches computed and cached here, or ``data=`` a data config's test split), the
pruners (``conf/pruner/``), the estimator (``conf/estimator/``) and reports pose AUC, mAP and
precision/recall/F1 in ``output_dir`` (``results.json``, ``results.md``, figures). Sharding
(``shard=i/n``, ``merge=``) and every option: docs/evaluation.md.

Examples::

    python -m lmc_kornia.evaluate pairs_file=pairs_with_gt.txt image_dir=. \
        "pruners=[none,ratio,adalam,ransac_only,lmf,lmcnet]" checkpoint=pose-v2
    python -m lmc_kornia.evaluate data=mismatch data.root=rs_mismatch_sift "pruners=[none,oracle,lmf,adalam]"
    python -m lmc_kornia.evaluate +eval_experiment=robustness checkpoint=outputs/train/<run>/lmc_refiner.pt
    python -m lmc_kornia.evaluate "merge=[part0,part1]" output_dir=all
"""

from __future__ import annotations

import json
import logging
import re
from importlib import resources
from pathlib import Path
from typing import Any

import hydra
from hydra.utils import get_class, instantiate
from omegaconf import DictConfig, OmegaConf

from lmc_kornia.cli.entry_points import user_errors
from lmc_kornia.data.pipeline.jobs import parse_shard
from lmc_kornia.evaluation.records import dataset_records, pairs_file_records
from lmc_kornia.evaluation.report import (
    finite_json,
    json_default,
    markdown_table,
    merge_shard_results,
    plot_pose_accuracy,
    score_pruners,
    summarize,
)
from lmc_kornia.evaluation.robustness import robustness
from lmc_kornia.evaluation.stage_cache import StageCache
from lmc_kornia.files import write_text_atomic
from lmc_kornia.runtime import match_threads_to_cpus, resolve_device, tune_malloc
from lmc_kornia.twoview.drawing import draw_matches
from lmc_kornia.twoview.estimators import PairPose
from lmc_kornia.twoview.pruners import KeepAll, LMCNetPruner, Pruner, Record

log = logging.getLogger(__name__)


def _plain(node: Any) -> Any:
    return OmegaConf.to_container(node, resolve=True) if isinstance(node, DictConfig) else node


#: keys of ``cfg.estimator`` that are the pair's threshold (:class:`PairPose`) or a pruner's, not
#: the estimator class's own (eval.yaml sets them for every ``estimator=``)
POSE_KEYS = ("preset", "threshold", "confidence", "yfcc_threshold_px", "f_threshold_px", "repeats")


def build_pose(cfg: DictConfig) -> PairPose:
    """The robust estimator of ``conf/estimator/<name>.yaml`` (its ``_target_`` called with the
    file's other settings) with the pair's threshold preset; a new estimator is a class and a yaml.

    Raises:
        ValueError: an estimator that cannot be built (a wrong setting, poselib not installed),
            named with the setting.
    """
    spec = _plain(cfg.estimator)
    target = spec.pop("_target_", None)
    if not target:
        raise ValueError("estimator: no _target_ (choose one of conf/estimator/: estimator=ransac|...)")
    try:
        # the class called directly (not hydra's instantiate): its ValueErrors reach the user as they are
        estimator = get_class(target)(**{k: v for k, v in spec.items() if k not in POSE_KEYS})
    except (ImportError, TypeError) as err:
        raise ValueError(f"estimator ({target}): {err}") from err
    return PairPose(
        estimator, spec["preset"], spec["threshold"], spec["confidence"], spec["yfcc_threshold_px"],
        spec.get("repeats", 1),
    )  # fmt: skip


def available_pruners() -> list[str]:
    """The names ``pruners=[...]`` takes: one ``conf/pruner/<name>.yaml`` each."""
    folder = resources.files("lmc_kornia.conf") / "pruner"
    return sorted(p.name.removesuffix(".yaml") for p in folder.iterdir() if p.name.endswith(".yaml"))


def build_pruners(cfg: DictConfig, pose: PairPose) -> dict[str, Pruner]:
    """The pruners of ``cfg.pruners``, each built from ``conf/pruner/<name>.yaml`` (``_target_``,
    its settings interpolated from the top-level config, and ``_runtime_``: the objects the
    command gives it, here ``pose``). Checked up front: an unknown name lists the known ones."""
    known = available_pruners()
    unknown = [p for p in cfg.pruners if p not in known]
    if unknown:
        raise ValueError(f"unknown pruners {unknown}; known: {known}")
    runtime = {"pose": pose}
    root = cfg.copy()  # each pruner's ${...} settings resolve against the command's config
    OmegaConf.set_struct(root, False)
    out: dict[str, Pruner] = {}
    for name in cfg.pruners:
        root["_pruner_"] = OmegaConf.load(str(resources.files("lmc_kornia.conf") / "pruner" / f"{name}.yaml"))
        spec = OmegaConf.to_container(root["_pruner_"], resolve=True)
        assert isinstance(spec, dict)
        given = {k: runtime[k] for k in spec.pop("_runtime_", [])}
        # the class called directly (not hydra's instantiate): its ValueErrors reach the user as they are
        out[name] = get_class(spec.pop("_target_"))(**spec, **given)
    return out


def dataset_name(cfg: DictConfig) -> str:
    """A name for the evaluated pairs: ``name``, else the pairs file's folder or the data module's class."""
    if cfg.name:
        return str(cfg.name)
    if cfg.pairs_file:
        return Path(cfg.pairs_file).resolve().parent.name
    return str(cfg.data._target_).rsplit(".", 1)[-1]


def load_records(cfg: DictConfig) -> tuple[list[Record], dict[str, Any]]:
    """The pairs of ``cfg.pairs_file`` or of ``cfg.data``'s test split as records, and the stage
    statistics."""
    if cfg.pairs_file:
        cache = StageCache(cfg.cache_dir, _plain(cfg.features), _plain(cfg.matching))
        records = pairs_file_records(
            cfg.pairs_file,
            cfg.image_dir,
            cache,
            cfg.label_threshold_px,
            cfg.max_pairs,
            cfg.progress,
            parse_shard(cfg.shard),
        )
        n = max(len(records), 1)
        stages = {
            **cache.stats,
            "features_ms_per_pair": cache.time_ms["features"] / n,
            "matching_ms_per_pair": cache.time_ms["matches"] / n,
            "cache": [str(cache.feat_path), str(cache.match_path)],
        }
        return records, stages
    dm = instantiate(cfg.data, _convert_="all")
    ds = dm.dataset("test") if hasattr(dm, "dataset") else dm.test_dataloader().dataset
    norm = getattr(dm, "normalization", "intrinsics")
    shard = parse_shard(cfg.shard)
    records = dataset_records(ds, norm, dataset_name(cfg), cfg.max_pairs, cfg.progress, shard)
    return records, {}


def check_config(cfg: DictConfig) -> None:
    """Every setting checked before any work: features and matches take minutes, and an estimator
    name or an output folder found wrong only afterwards costs them again.

    Raises:
        ValueError: naming the setting and the allowed values.
    """
    from lmc_kornia.twoview.features import DETECTORS
    from lmc_kornia.twoview.matching import MATCHERS

    resolve_device(cfg.device)  # an unknown device, or CUDA where there is none, named now
    build_pose(cfg)  # the estimator and its preset (a wrong method, no poselib) named now
    if cfg.get("robustness") and cfg.shard:
        raise ValueError(
            "+eval_experiment=robustness does not shard (merge= joins the per-pair rows only): run it whole"
        )
    if cfg.pairs_file:
        if cfg.features.detector not in DETECTORS:
            raise ValueError(
                f"features.detector must be one of {list(DETECTORS)}, got {cfg.features.detector!r}"
            )
        if cfg.matching.matcher not in MATCHERS:
            raise ValueError(
                f"matching.matcher must be one of {list(MATCHERS)}, got {cfg.matching.matcher!r}"
            )
        wanted = cfg.features.get("matcher")  # features=disk_lightglue: prepare's one-group choice
        if wanted is not None and wanted != cfg.matching.matcher:
            raise ValueError(
                f"features.matcher={wanted} is prepare's setting; evaluate matches with "
                f"matching.matcher={wanted} (got matching.matcher={cfg.matching.matcher!r})"
            )
        if cfg.matching.matcher == "lightglue" and cfg.features.detector != "disk":
            raise ValueError(
                "matching.matcher=lightglue is DISK's LightGlue: it needs features=disk, "
                f"got features.detector={cfg.features.detector!r}"
            )
    out = Path(cfg.output_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write_test"
        probe.write_text("")
        probe.unlink()
    except OSError as err:
        raise ValueError(f"output_dir={out} is not writable ({err})") from err


def _write_report(out: Path, name: str, summary: dict[str, dict[str, Any]], pairs: int) -> None:
    table = markdown_table(summary)
    print(f"\n{name}: {pairs} pairs\n{table}")
    write_text_atomic(out / "results.md", table + "\n")


def merge(cfg: DictConfig) -> dict[str, Any]:
    """``merge=[dir or results.json, ...]``: one report from the shards of ``evaluate shard=i/n``
    (the same ``results.json``/``.md`` and pose plot an unsharded run writes, without figures)."""
    paths = [Path(p) / "results.json" if Path(p).is_dir() else Path(p) for p in cfg.merge]
    docs = []
    for p in paths:
        try:
            docs.append(json.loads(p.read_text()))
        except (OSError, json.JSONDecodeError) as err:
            raise ValueError(f"merge: cannot read {p} ({err})") from err
    rows, info = merge_shard_results(docs)
    summary = {name: summarize(r) for name, r in rows.items()}
    out = Path(cfg.output_dir)
    if any(p.parent.resolve() == out.resolve() for p in paths):
        raise ValueError(f"merge: output_dir={out} holds one of the shards' results; choose another folder")
    out.mkdir(parents=True, exist_ok=True)
    errs = {n: [p["pose_err"] for p in r if "pose_err" in p] for n, r in rows.items()}
    if cfg.plots and any(errs.values()):
        plot_pose_accuracy({n: e for n, e in errs.items() if e}, out / "pose_accuracy.png")
    doc = {
        "config": docs[0]["config"],
        **info,
        "merged_from": [str(p) for p in paths],
        "stages": [d.get("stages", {}) for d in docs],
        "results": {name: {**summary[name], "per_pair": rows[name]} for name in rows},
    }
    write_text_atomic(out / "results.json", json.dumps(finite_json(doc), indent=2, default=json_default))
    _write_report(out, info["dataset"], summary, info["pairs"])
    return summary


def evaluate_sweep(cfg: DictConfig) -> dict[str, Any]:
    """``+eval_experiment=ablations sweep_dir=<dir>``: every finished run of a training sweep
    (:mod:`lmc_kornia.evaluation.ablations`) on each set of ``ablations.sets`` (the same pairs,
    the same estimator), beside RANSAC on every match; writes ``ablations.json`` and ``.md``."""
    from lmc_kornia.evaluation.ablations import (
        ablation_markdown,
        ablation_table,
        orderings,
        run_facts,
        sweep_runs,
    )

    runs, unfinished = sweep_runs(cfg.sweep_dir)
    if unfinished:
        log.warning("left out, not finished: %s", unfinished)
    check_config(cfg)
    pose = build_pose(cfg)
    pruners: dict[str, Pruner] = {"none": KeepAll()}
    pruners.update({r.key: LMCNetPruner(str(r.weight), None, cfg.pseudo_focal, cfg.device) for r in runs})
    per_set: dict[str, dict[str, dict[str, Any]]] = {}
    for name, overrides in cfg.ablations.sets.items():
        set_cfg = OmegaConf.merge(cfg, overrides, {"name": name})
        records, _ = load_records(set_cfg)
        if not records:
            raise ValueError(f"ablations.sets.{name} gave no pairs")
        res = score_pruners(records, pruners, pose, cfg.progress)
        per_set[name] = {k: summarize(r["per_pair"]) | {"pairs": len(records)} for k, r in res.items()}
    per_run = [
        {
            "variant": r.variant,
            "seed": r.seed,
            "path": str(r.path),
            "facts": run_facts(r, sum(p.numel() for p in pruners[r.key].refiner.net.parameters())),
            "sets": {name: per_set[name][r.key] for name in per_set},
        }
        for r in runs
    ]
    table = ablation_table(per_run)
    reference = {name: per_set[name]["none"] for name in per_set}
    checks = orderings(table)
    out = Path(cfg.output_dir)
    doc = {
        "config": OmegaConf.to_container(cfg, resolve=True),
        "sweep_dir": str(cfg.sweep_dir),
        "unfinished": unfinished,
        "table": table,
        "reference_ransac_all": reference,
        "orderings": checks,
        "runs": per_run,
    }
    write_text_atomic(out / "ablations.json", json.dumps(finite_json(doc), indent=2, default=json_default))
    text = ablation_markdown(table, reference, checks)
    write_text_atomic(out / "ablations.md", text)
    print(text)
    return doc


def evaluate(cfg: DictConfig) -> dict[str, Any]:
    """Run the stages of the module docstring; returns the per-pruner summary."""
    if cfg.merge:
        return merge(cfg)
    if cfg.get("sweep_dir"):
        return evaluate_sweep(cfg)
    shard = parse_shard(cfg.shard)
    check_config(cfg)
    pose = build_pose(cfg)
    pruners = build_pruners(cfg, pose)
    records, stages = load_records(cfg)
    if not records:
        where = f" in shard {cfg.shard}" if shard else ""
        raise ValueError(f"dataset {dataset_name(cfg)!r} gave no pairs{where}")
    for pruner in pruners.values():
        pruner.check(records[0], dataset_name(cfg))
    res = score_pruners(records, pruners, pose, cfg.progress)
    summary = {name: summarize(r["per_pair"]) for name, r in res.items()}
    out = Path(cfg.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    errs = {n: [p["pose_err"] for p in r["per_pair"] if "pose_err" in p] for n, r in res.items()}
    if cfg.plots and any(errs.values()):
        plot_pose_accuracy({n: e for n, e in errs.items() if e}, out / "pose_accuracy.png")
    drawn = []
    for i, rec in enumerate(records[: cfg.visualize]):
        for name in pruners:
            safe = re.sub(r"[^A-Za-z0-9._-]+", "_", f"{i:03d}_{rec['name']}_{name}")
            p = out / "matches" / f"{safe}.png"
            if draw_matches(rec, res[name]["kept_masks"][i], p):
                drawn.append(str(p))
    extra: dict[str, Any] = {}
    if cfg.get("robustness"):
        rb = cfg.robustness
        extra["robustness"] = robustness(records, pruners, out, rb.extra_outliers, rb.ratio_bins, rb.seed)
    doc = {
        "config": OmegaConf.to_container(cfg, resolve=True),
        "dataset": dataset_name(cfg),
        "pairs": len(records),
        "shard": list(shard) if shard else None,
        "stages": stages,
        "results": {name: {**summary[name], "per_pair": res[name]["per_pair"]} for name in pruners},
        "figures": drawn,
        **extra,
    }
    write_text_atomic(out / "results.json", json.dumps(finite_json(doc), indent=2, default=json_default))
    _write_report(out, dataset_name(cfg), summary, len(records))
    return summary


@hydra.main(version_base="1.3", config_path="pkg://lmc_kornia.conf", config_name="eval")
def main(cfg: DictConfig) -> None:
    """Hydra entry point (console script ``lmc-eval``)."""
    tune_malloc()
    match_threads_to_cpus()
    with user_errors("evaluate"):
        evaluate(cfg)


if __name__ == "__main__":
    main()
