"""``prose bench``: every method on the same pairs, at graded difficulty (method.md "Metrics").

Suites (:data:`SUITES`) are lists of difficulty levels; a level is a set of ``SynthConfig``
overrides, and every level renders the same seeds (``--seed``, ``--seed + 1``, ...), so two
levels differ in their difficulty only, not in their rooms. ``--adt DIR`` adds the real pairs
found under DIR (:func:`adt_pairs`).

Methods (:data:`METHODS`) are a table of name -> PROSE configuration override or scene-level
baseline; a method that cannot run here (a matcher backend this version lacks, a module that is
not installed) is reported as not available, with the reason, and everything else still runs.

Every step runs in a fresh process, so its peak memory is its own: first the pair is prepared
(rendered, then loaded and its geometry computed once: the baselines' input clouds, the same
downsampled clouds PROSE registers), then each method runs on it. Errors are recorded in the row
and count as failures.

Outputs in OUT: ``bench.json`` (every pair and method: errors, per-stage seconds, peak RSS,
correspondence counts; summaries per level and over all pairs), ``bench.md`` (the tables, also
printed) and ``rr_vs_overlap.png`` / ``rr_vs_moved.png`` (both from ``prose.eval.bench_report``).
"""

from __future__ import annotations

import argparse
import resource
import shutil
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from prose.allocator import reuse_freed_memory
from prose.chain import steps
from prose.config import ConfigError, json_object, load_config, validate, with_overrides
from prose.eval.baselines import available, run_baseline
from prose.eval.bench_pairs import adt_pairs, random_frame, reframe_bundle, synthetic_pairs
from prose.eval.bench_report import format_report, has_matplotlib, write_plots
from prose.eval.change_metrics import (
    change_counts,
    findable_changes,
    gt_object_points,
    node_objects,
    shown_changes,
    summarize_changes,
)
from prose.eval.metrics import (
    CorrespondenceCounts,
    PairError,
    correspondence_counts,
    gt_node_pairs,
    pair_error,
    summarize,
    summarize_correspondence,
)
from prose.eval.synth import SynthConfig, render_pair
from prose.io.artifacts import read_npz, write_json, write_npz
from prose.io.capture import load_capture
from prose.io.result import ROLES
from prose.progress import StageDisplay
from prose.runner import register_pair
from prose.stages import geometry
from prose.stages.registration.scale import scale_graph

CAPTURE_STAGES = ("decode", "geometry", "segmentation", "fusion")


@dataclass(frozen=True)
class Level:
    """One difficulty: ``synth`` overrides SynthConfig; ``axis`` is the factor it varies
    (None: the default difficulty, which sits on every axis)."""

    name: str
    axis: str | None
    synth: dict = field(default_factory=dict)


DEFAULT = Level("default", None)
_GRADED = (
    Level("overlap-30", "overlap", {"overlap": 0.3}),
    DEFAULT,
    Level("overlap-80", "overlap", {"overlap": 0.8}),
    Level("moved-0", "moved", {"n_moved": 0}),
    Level("moved-4", "moved", {"n_moved": 4}),
    Level("yaw", "rotation", {"rotation": "yaw"}),
    Level("noise-0", "noise", {"depth_noise": 0.0, "depth_dropout": 0.0, "edge_dropout": False}),
    Level("noise-x4", "noise", {"depth_noise": 0.01}),
)
# Non-metric source (scale 1/s in T_ref_src): needs the registration's scale estimation.
_SCALE = (Level("scale-0.5", "scale", {"source_scale": 0.5}), Level("scale-2", "scale", {"source_scale": 2.0}))
SUITES: dict[str, tuple[Level, ...]] = {
    "default": (DEFAULT,),
    "graded": _GRADED,
    "scale": _SCALE,
    "all": _GRADED + _SCALE,
    "adt": (),
}


@dataclass(frozen=True)
class Method:
    """``kind`` "prose": the pipeline with ``config`` merged onto the run's configuration;
    ``kind`` "baseline": :func:`prose.eval.baselines.run_baseline` ``baseline``."""

    kind: str
    config: dict = field(default_factory=dict)
    baseline: str = ""


METHODS: dict[str, Method] = {
    "prose-appearance": Method("prose", {"matcher": {"backend": "appearance"}}),
    "prose-simulated": Method("prose", {"matcher": {"backend": "simulated"}}),
    "fpfh_ransac": Method("baseline", baseline="fpfh_ransac"),
    "fpfh_ransac_icp": Method("baseline", baseline="fpfh_ransac_icp"),
    "teaser_fpfh": Method("baseline", baseline="teaser_fpfh"),
}


def method_config(config_path: str | None, preset: str | None, override: dict):
    """The run's configuration (file, preset) with a method's override merged on (ConfigError)."""
    return with_overrides(load_config(config_path, preset), override)


def unavailable(name: str, config_path: str | None = None, preset: str | None = None) -> str | None:
    """None when method ``name`` can run here, else why not."""
    method = METHODS[name]
    if method.kind == "baseline":
        return available(method.baseline)
    try:
        method_config(config_path, preset, method.config)
    except ConfigError as exc:
        return str(exc)
    return None


# --------------------------------------------------------------------------- pairs


# --------------------------------------------------------------------------- workers (fresh processes)


def _peak_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _process_cpu() -> float:
    """User + system CPU seconds of this process so far (a fresh process per step: imports included;
    PROSE runs in this one process, ``register_pair(parallel=False)``)."""
    r = resource.getrusage(resource.RUSAGE_SELF)
    return round(r.ru_utime + r.ru_stime, 3)


def prepare_pair(pair: dict, config_path: str | None, preset: str | None) -> dict:
    """Render a synthetic pair (ADT pairs exist already), load both captures and compute their
    geometry once; the downsampled clouds go to ``DIR/clouds.npz`` for the baselines."""
    conf = load_config(config_path, preset)
    times, info = {}, {}
    pair_dir = Path(pair["dir"])
    if pair["kind"] == "synthetic":
        t0 = time.perf_counter()
        gt = render_pair(pair_dir, pair["seed"], SynthConfig(**pair["synth"]), overwrite=True)
        times["render"] = time.perf_counter() - t0
        refs = {
            "reference": str(pair_dir / "reference"),
            "source": str(pair_dir / "source"),
            "T_ref_src": gt["T_ref_src"],
        }
        info = {"overlap_measured": gt["overlap"]["measured"], "moved": gt["moved"], "removed": gt["removed"]}
    else:  # ADT: the source in a random frame of its own, T_ref_src composed accordingly
        G = random_frame(pair["seed"])
        source = reframe_bundle(pair["source"], pair_dir / "source", G)
        refs = {
            "reference": pair["reference"],
            "source": str(source),
            "T_ref_src": (np.asarray(pair["T_ref_src"], float) @ np.linalg.inv(G)).tolist(),
        }
    clouds = {}
    for role in ROLES:
        t0 = time.perf_counter()
        cap = load_capture(refs[role], conf.capture, name=role)
        t1 = time.perf_counter()
        geo = geometry.run(conf.geometry, cap)
        clouds[role] = geo.down_points / np.float32(geo.capture_scale)  # the capture's own frame, as T_ref_src
        times[f"{role}_load"], times[f"{role}_geometry"] = t1 - t0, time.perf_counter() - t1
    write_npz(pair_dir / "clouds.npz", reference=clouds["reference"], source=clouds["source"])
    return {**refs, **info, "timings_s": {k: round(v, 3) for k, v in times.items()}, "peak_rss_mb": _peak_mb()}


def run_prose(
    pair: dict, override: dict, config_path: str | None, preset: str | None, progress: str | None = None
) -> dict:
    """PROSE on one pair: errors, per-stage seconds, peak RSS, correspondence counts (every
    reported correspondence, and those supporting the returned transform)."""
    conf = method_config(config_path, preset, override)
    # progress: the title of the stage display on stderr (prose.progress), None for none.
    display = StageDisplay(len(steps(conf, "registration")), sys.stderr, title=progress) if progress else None
    try:
        # One process, as a service worker runs the stages: the bench measures what a pair costs
        # (prose register parses side by side, for its wall time: docs/pipeline.md, "Fourth round").
        result = register_pair(conf, pair["reference"], pair["source"], hooks=display, parallel=False)
    finally:
        if display is not None:
            display.close(f"{progress}: registration done")
    doc = result.document
    T_gt = np.asarray(pair["T_ref_src"], float)
    err = pair_error(np.asarray(doc["transform"]["matrix"]), T_gt, doc["valid"], doc["transform"]["scale"])
    gt = gt_node_pairs(_capture_frame_graph(result.reference), _capture_frame_graph(result.source), T_gt)
    predicted = [(m["reference_node"], m["source_node"]) for m in doc["correspondences"]]
    selected = [(m["reference_node"], m["source_node"]) for m in doc["correspondences"] if m["selected"]]
    t = doc["timings_s"]
    stages = {s: round(sum(t[r].get(s, 0.0) for r in ROLES), 3) for s in CAPTURE_STAGES}
    stages.update(correspondence=t["correspondence"], registration=t["registration"])
    c = result.cpu_timings
    cpu = {s: round(sum(c[r].get(s, 0.0) for r in ROLES), 3) for s in CAPTURE_STAGES}
    cpu.update(correspondence=c["correspondence"], registration=c["registration"])
    out = {
        **_errors(err),
        "reason": doc["reason"],
        "registration_method": doc["registration"]["method"],
        "nodes": [len(doc["scene_graphs"][r]["nodes"]) for r in ROLES],
        "timings_s": stages,
        "total_s": t["total"],
        "cpu_s": cpu,
        "total_cpu_s": c["total"],
        "process_cpu_s": _process_cpu(),
        "peak_rss_mb": _peak_mb(),
        "correspondence": correspondence_counts(predicted, gt).to_json(),
        "correspondence_selected": correspondence_counts(selected, gt).to_json(),
    }
    if "moved" in pair:  # a synthetic pair: its ground truth records the changes
        out["changes"] = change_detection(result, T_gt, pair, conf.changes)
    return out


def change_detection(result, T_gt: np.ndarray, truth: dict, conf) -> dict:
    """The change-detection counts of one registered pair (:func:`prose.eval.change_metrics.change_counts`):
    nodes mapped to ground-truth objects through the captures' masks, as the correspondence metric
    maps them; ``truth`` has gt.json's ``moved`` and ``removed``, scored as the captures show them
    (:func:`prose.eval.change_metrics.shown_changes`); ``conf``: the ChangesConfig."""
    parsed = (result.reference, result.source)
    objects = (gt_object_points(parsed[0]), gt_object_points(parsed[1]))
    node_gt = (node_objects(parsed[0].graph, objects[0]), node_objects(parsed[1].graph, objects[1]))
    f_ref, f_src = (p.geometry.capture_scale for p in parsed)
    T_geo = np.diag([f_ref] * 3 + [1.0]) @ np.asarray(T_gt, float) @ np.diag([1.0 / f_src] * 3 + [1.0])
    shown = shown_changes(truth, parsed, node_gt, conf)
    findable = findable_changes(shown, parsed, objects, node_gt, T_geo, conf)
    return change_counts(result.document["changes"], node_gt, shown, findable)


def _capture_frame_graph(parsed):
    """The parsed capture's scene graph in the capture's own frame (the frame of T_ref_src)."""
    f = parsed.geometry.capture_scale
    return parsed.fusion.graph if f == 1.0 else scale_graph(parsed.fusion.graph, 1.0 / f)


def run_scene_baseline(pair: dict, name: str) -> dict:
    """A scene-level baseline on the pair's prepared clouds."""
    clouds = read_npz(Path(pair["dir"]) / "clouds.npz")
    t0 = time.perf_counter()
    b = run_baseline(name, clouds["reference"], clouds["source"])
    total = time.perf_counter() - t0
    err = pair_error(b.transform, np.asarray(pair["T_ref_src"], float), b.valid)
    return {
        **_errors(err),
        "reason": None if b.valid else "degenerate transform",
        "timings_s": b.timings_s,
        "total_s": round(total, 3),
        "peak_rss_mb": _peak_mb(),
    }


def _finite(value):
    """``value`` with every NaN / infinity replaced by None (bench.json stays strict JSON)."""
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_finite(v) for v in value]
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value


def _errors(err) -> dict:
    return {"valid": err.valid, "registered": err.registered, "rre_deg": err.rre_deg, "rte_m": err.rte_m}


def _failed(exc: BaseException) -> dict:
    return {
        "valid": False,
        "registered": False,
        "rre_deg": float("nan"),
        "rte_m": float("nan"),
        "reason": f"error: {type(exc).__name__}: {exc}",
        "timings_s": {},
        "total_s": float("nan"),
        "peak_rss_mb": float("nan"),
    }


# --------------------------------------------------------------------------- run


def run_pairs(
    pairs: list[dict],
    methods: list[str],
    config_path: str | None,
    preset: str | None,
    keep: bool,
    on_pair=None,
    progress: bool = False,
) -> list[dict]:
    """Prepare each pair, run every method on it, each step in a fresh process; ``on_pair(records)``
    after each pair (the CLI rewrites bench.json, so an interrupted run keeps what it did);
    ``progress``: each PROSE run shows its stages on stderr (``prose.progress``)."""
    records = []
    ctx = get_context("spawn")
    with ProcessPoolExecutor(
        max_workers=1, mp_context=ctx, max_tasks_per_child=1, initializer=reuse_freed_memory
    ) as pool:
        for pair in pairs:
            record = {k: pair[k] for k in ("id", "level", "axis", "seed", "kind")}
            record["synth"] = pair.get("synth")
            try:
                prepared = pool.submit(prepare_pair, pair, config_path, preset).result()
            except Exception as exc:  # a pair that cannot be prepared fails every method, and says why
                record.update(
                    prepare={"error": f"{type(exc).__name__}: {exc}"}, methods={m: _failed(exc) for m in methods}
                )
                records.append(record)
                print(f"{pair['id']}: could not be prepared: {exc}", flush=True)
                continue
            pair = {
                **pair,
                **{k: prepared[k] for k in ("reference", "source", "T_ref_src", "moved", "removed") if k in prepared},
            }
            record["prepare"] = {k: v for k, v in prepared.items() if k not in ROLES}
            record["methods"] = {}
            for name in methods:
                m = METHODS[name]
                job = (
                    pool.submit(
                        run_prose, pair, m.config, config_path, preset, f"{pair['id']} {name}" if progress else None
                    )
                    if m.kind == "prose"
                    else pool.submit(run_scene_baseline, pair, m.baseline)
                )
                try:
                    record["methods"][name] = job.result()
                except Exception as exc:  # recorded in the row and counted as a failure
                    record["methods"][name] = _failed(exc)
            records.append(record)
            print(_progress(record), flush=True)
            if on_pair is not None:
                on_pair(records)
            if not keep:  # rendered pairs, re-framed ADT sources (hard links), clouds.npz
                shutil.rmtree(pair["dir"], ignore_errors=True)
    return records


def _progress(record: dict) -> str:
    parts = []
    for name, r in record["methods"].items():
        mark = "ok" if r["registered"] else ("invalid" if not r["valid"] else "wrong")
        parts.append(f"{name} {mark} ({r['rre_deg']:.1f}°, {r['rte_m'] * 100:.0f} cm, {r['total_s']:.0f} s)")
    return f"{record['id']}: " + "; ".join(parts)


def run_bench(args: argparse.Namespace) -> int:
    out = Path(args.out)
    synth_options = json_object(args.synth_options, "--synth-options")
    levels = SUITES[args.suite]
    for lv in levels:  # fail before any pair runs
        validate(SynthConfig, {**lv.synth, **synth_options}, f"synth configuration of level {lv.name}")
    if args.suite == "adt" and not args.adt:
        raise ConfigError("--suite adt needs --adt DIR")
    methods = args.methods.split(",") if args.methods else list(METHODS)
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        raise ConfigError(f"unknown method(s) {', '.join(unknown)}; known: {', '.join(METHODS)}")
    status = {m: unavailable(m, args.config, args.preset) for m in methods}
    runnable = [m for m in methods if status[m] is None]
    pairs = synthetic_pairs(levels, args.seed, args.pairs, out, synth_options)
    if args.adt:
        pairs += adt_pairs(args.adt, out)
    out.mkdir(parents=True, exist_ok=True)
    for m, why in status.items():
        if why:
            print(f"{m}: not available ({why})")
    if not has_matplotlib():
        print("plots: skipped, matplotlib is not installed (pip install 'prose[dev]')")

    def write(records: list[dict]) -> dict:
        report = build_report(records, status, args.suite)
        write_json(out / "bench.json", _finite(report))
        return report

    records = run_pairs(pairs, runnable, args.config, args.preset, args.keep, on_pair=write, progress=not args.quiet)
    report = write(records)
    text = format_report(report)
    (out / "bench.md").write_text(text + "\n")
    plots = write_plots(report, out) if has_matplotlib() else []
    print()
    print(text)
    print(f"\nwrote {out / 'bench.json'}, {out / 'bench.md'}" + "".join(f", {p}" for p in plots))
    return 0


# --------------------------------------------------------------------------- report


def build_report(records: list[dict], status: dict[str, str | None], suite: str) -> dict:
    """The bench.json document: methods, every pair, summaries per level and over all pairs."""
    levels = list(dict.fromkeys(r["level"] for r in records))
    runnable = [m for m, why in status.items() if why is None]
    summary = {
        lv: {m: summarize_method([r for r in records if r["level"] == lv], m) for m in runnable} for lv in levels
    }
    return {
        "suite": suite,
        "methods": {m: {"available": why is None, "reason": why, "kind": METHODS[m].kind} for m, why in status.items()},
        "levels": levels,
        "summary": summary,
        "summary_all": {m: summarize_method(records, m) for m in runnable},
        "explain": failures_to_explain(records, runnable),
        "pairs": records,
    }


def summarize_method(records: list[dict], method: str) -> dict:
    """Registration summary (RR, VR, RRE / RTE mean and median), mean seconds per stage, the
    largest peak RSS, and for PROSE the correspondence summary (NP, NR, F1, CR)."""
    rows = [r["methods"][method] for r in records if method in r["methods"]]
    out = summarize([PairError(x["rre_deg"], x["rte_m"], x["valid"]) for x in rows])
    stages = list(dict.fromkeys(k for x in rows for k in x["timings_s"]))  # first-seen order: the stage order
    out["stage_s"] = {k: _nanmean([x["timings_s"].get(k, np.nan) for x in rows]) for k in stages}
    out["total_s"] = _nanmean([x["total_s"] for x in rows])
    cpu_rows = [x for x in rows if "cpu_s" in x]
    if cpu_rows:
        out["stage_cpu_s"] = {k: _nanmean([x["cpu_s"].get(k, np.nan) for x in cpu_rows]) for k in stages}
        out["total_cpu_s"] = _nanmean([x["total_cpu_s"] for x in cpu_rows])
        out["process_cpu_s"] = _nanmean([x["process_cpu_s"] for x in cpu_rows])
    out["peak_rss_mb"] = (
        float(np.nanmax([x["peak_rss_mb"] for x in rows]))
        if rows and not all(np.isnan(x["peak_rss_mb"]) for x in rows)
        else float("nan")
    )
    if METHODS[method].kind == "prose":
        for key in ("correspondence", "correspondence_selected"):
            counts = [CorrespondenceCounts(**x[key]) for x in rows if key in x]
            out[key] = summarize_correspondence(counts)
        out["changes"] = summarize_changes([x["changes"] for x in rows if "changes" in x])
    return out


def _nanmean(values) -> float:
    v = np.asarray(values, float)
    return float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")


def failures_to_explain(records: list[dict], methods: list[str]) -> list[dict]:
    """Every (pair, PROSE method) where PROSE did not register the pair but a baseline did."""
    out = []
    for r in records:
        ok_baselines = [m for m in methods if METHODS[m].kind == "baseline" and r["methods"][m]["registered"]]
        for m in methods:
            x = r["methods"][m]
            if METHODS[m].kind == "prose" and not x["registered"] and ok_baselines:
                out.append(
                    {
                        "pair": r["id"],
                        "method": m,
                        "valid": x["valid"],
                        "reason": x["reason"],
                        "rre_deg": x["rre_deg"],
                        "rte_m": x["rte_m"],
                        "baselines_registered": ok_baselines,
                    }
                )
    return out
