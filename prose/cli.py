"""Command line: ``prose register | demo | synth | bench | bench-correspondence | bench-registration |
bench-scale | import-adt | tiny-models | submit``, and ``serve | worker`` from the ``prose.commands`` entry points of
the service and the workers.

Exit codes: 0 success (a registration that ran but is not valid still exits 0 and says so in
the result), 2 bad input or configuration (the message says which file and what is wrong),
3 a stage that could not do its work on acceptable input (a VLM server that stayed unreachable,
a listing with no usable names).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.metadata
import json
import os
import sys
import tempfile
from collections.abc import Iterable
from importlib.metadata import EntryPoint
from pathlib import Path

import numpy as np

from prose.allocator import reuse_freed_memory
from prose.chain import steps
from prose.client import Client, ServiceError
from prose.config import PRESETS, ConfigError, json_object, load_config
from prose.eval import bench, bench_correspondence, tiny_models
from prose.eval.bench_registration import add_parser as add_bench_registration
from prose.eval.bench_scale import add_parser as add_bench_scale
from prose.eval.metrics import pair_error
from prose.eval.synth import main_synth, render_pair
from prose.io.adt import main_import_adt
from prose.io.capture import CaptureError
from prose.models.vlm_types import VLMError
from prose.progress import JobFollower, StageDisplay
from prose.runner import register_pair
from prose.stages.tracking import SegmentationError

#: Entry-point group of the subcommands other packages add (``serve``, ``worker``).
COMMANDS_GROUP = "prose.commands"


def _add_config_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", help="JSON file with a partial PipelineConfig (docs/cli.md)")
    p.add_argument("--preset", choices=sorted(PRESETS), help="named configuration preset")


def _display(args: argparse.Namespace, total: int, title: str) -> StageDisplay:
    return StageDisplay(total, sys.stderr, "quiet" if args.quiet else "auto", title)


def _write_report(path: str | None, html: str) -> None:
    if path:
        Path(path).write_text(html, encoding="utf-8")
        print(f"wrote the report {path}", file=sys.stderr)


def cmd_register(args: argparse.Namespace) -> int:
    conf = load_config(args.config, args.preset)
    display = _display(args, len(steps(conf, "registration")), "registering")
    try:
        parallel = False if args.one_process else None
        result = register_pair(
            conf, args.reference, args.source, artifacts=args.artifacts, hooks=display, parallel=parallel
        )
    finally:
        display.close()
    doc = result.document
    if args.report and result.result is not None:
        _write_report(args.report, result.result.report_html())
    text = json.dumps(doc, indent=1)
    if args.output == "-":
        print(text)
    else:
        Path(args.output).write_text(text + "\n")
        status = "valid" if doc["valid"] else f"INVALID ({doc['reason']})"
        print(
            f"{status}; {sum(m['selected'] for m in doc['correspondences'])} correspondences support it; "
            f"{doc['timings_s']['total']:.2f} s; wrote {args.output}"
        )
    return 0


def cmd_synth(args: argparse.Namespace) -> int:
    gt = main_synth(args.out, args.seed, overwrite=args.overwrite, **json_object(args.options, "--options"))
    print(
        f"wrote {args.out}/reference, {args.out}/source and gt.json "
        f"({len(gt['objects'])} objects, moved {gt['moved']}, removed {gt['removed']})"
    )
    return 0


def _print_pair_report(result, gt: dict) -> None:
    doc = result.document
    err = pair_error(
        np.asarray(doc["transform"]["matrix"]), np.asarray(gt["T_ref_src"]), doc["valid"], doc["transform"]["scale"]
    )
    print("estimated T (source -> reference):")
    print(np.array2string(np.asarray(doc["transform"]["matrix"]), precision=4, suppress_small=True))
    print(
        f"valid={doc['valid']} method={doc['registration']['method']} score={doc['registration']['score']:.3f}"
        + (f" reason={doc['reason']}" if doc["reason"] else "")
    )
    print(f"RRE {err.rre_deg:.3f} deg   RTE {err.rte_m * 100:.2f} cm   registered={err.registered}")
    sg = doc["scene_graphs"]
    used = sum(m["selected"] for m in doc["correspondences"])
    print(
        f"scene graphs: reference {len(sg['reference']['nodes'])} nodes / {len(sg['reference']['edges'])} edges, "
        f"source {len(sg['source']['nodes'])} nodes / {len(sg['source']['edges'])} edges; "
        f"{len(doc['correspondences'])} correspondences, {used} supporting the transform"
    )
    print("timings (s):")
    for key, value in doc["timings_s"].items():
        if isinstance(value, dict):
            print(f"  {key:<15}" + "  ".join(f"{k} {v:.2f}" for k, v in value.items()))
        else:
            print(f"  {key:<15}{value:.2f}")


def cmd_demo(args: argparse.Namespace) -> int:
    conf = load_config(args.config, args.preset)
    with tempfile.TemporaryDirectory(prefix="prose-demo-") as tmp:
        out = Path(args.out) if args.out else Path(tmp)
        print(f"rendering synthetic pair (seed {args.seed}) into {out} ...")
        gt = render_pair(out, args.seed)
        # Stage artifacts only when the caller keeps the folder.
        result = register_pair(
            conf, out / "reference", out / "source", artifacts=out / "artifacts" if args.out else None
        )
        if args.output:
            Path(args.output).write_text(json.dumps(result.document, indent=1) + "\n")
        _print_pair_report(result, gt)
    return 0


def cmd_import_adt(args: argparse.Namespace) -> int:
    summary = main_import_adt(
        args.sequence, args.out, overwrite=args.overwrite, **json_object(args.options, "--options")
    )
    for b in summary["bundles"]:
        print(f"wrote {b['path']} ({b['n_frames']} frames, {b['instances']} instances)")
    if summary["pair"]:
        print(f"wrote {summary['pair']}")
    return 0


def cmd_tiny_models(args: argparse.Namespace) -> int:
    with contextlib.redirect_stdout(sys.stderr):  # the model packages print to stdout; it is the options' now
        tiny_models.write_all(args.out, args.seed)
    print(json.dumps(tiny_models.options(args.out, args.device), indent=1))
    return 0


def add_plugin_commands(sub: argparse._SubParsersAction, entry_points: Iterable[EntryPoint] | None = None) -> list[str]:
    """Add the subcommands of the installed ``prose.commands`` entry points (each names an
    ``add_parser(subparsers)``); ``prose`` itself never imports the packages that provide them.
    Returns the names added."""
    found = importlib.metadata.entry_points(group=COMMANDS_GROUP) if entry_points is None else entry_points
    names = []
    for ep in sorted(found, key=lambda e: e.name):
        ep.load()(sub)
        names.append(ep.name)
    return names


def _add_pair_commands(sub) -> None:
    """``register`` and ``demo``: the chain in this process."""
    p = sub.add_parser("register", help="register SOURCE onto REFERENCE and write the result JSON")
    p.add_argument("reference", help="capture bundle folder/.zip (or video / images with a model geometry backend)")
    p.add_argument("source")
    p.add_argument("-o", "--output", default="-", help="result JSON path ('-' = stdout)")
    p.add_argument("--artifacts", help="also write every stage's artifacts into this folder")
    p.add_argument("--report", help="also write the HTML report (one self-contained page) here")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    p.add_argument(
        "--one-process",
        action="store_true",
        help="parse both captures in this process, one after the other (by default, with two cores and "
        "captures of at most 300 frames, the reference's stages run in a forked child: for profilers)",
    )
    _add_config_args(p)
    p.set_defaults(func=cmd_register)

    p = sub.add_parser("demo", help="render a synthetic pair, register it, print the errors and timings")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", help="keep the rendered pair and artifacts here (default: a temporary folder)")
    p.add_argument("-o", "--output", help="also write the result JSON here")
    _add_config_args(p)
    p.set_defaults(func=cmd_demo)


def _add_data_commands(sub) -> None:
    """``synth`` and ``import-adt``: capture bundles with ground truth."""
    p = sub.add_parser("synth", help="render a synthetic pair of capture bundles with ground truth")
    p.add_argument("out")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--options", help='JSON SynthConfig overrides, e.g. \'{"overlap": 0.3, "n_moved": 4}\'')
    p.add_argument("--overwrite", action="store_true", help="replace a different pair already in OUT")
    p.set_defaults(func=cmd_synth)
    p = sub.add_parser(
        "import-adt", help="convert an Aria Digital Twin sequence into capture bundles (needs prose[aria])"
    )
    p.add_argument("sequence", help="ADT sequence folder (video.vrs, depth_images.vrs, segmentations.vrs, ...)")
    p.add_argument("out", help="bundle folder; with windows > 1, OUT/window_NN bundles and OUT/pair.json")
    p.add_argument("--options", help='JSON ADTImportConfig overrides, e.g. \'{"windows": 2, "interval_s": 0.5}\'')
    p.add_argument("--overwrite", action="store_true", help="replace an earlier import in OUT")
    p.set_defaults(func=cmd_import_adt)
    p = sub.add_parser(
        "tiny-models",
        help="write tiny randomly initialised Depth Anything 3 and SAM 3 checkpoints into OUT and print the "
        "options that point the foundation preset at them (smoke tests on CPU; needs the gpu extra)",
    )
    p.add_argument("out")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--device", default="cpu", help="torch device the printed options name (default cpu)")
    p.set_defaults(func=cmd_tiny_models)


def _add_bench_commands(sub) -> None:
    """``bench``, ``bench-correspondence`` and ``bench-registration`` (``prose.eval``)."""
    p = sub.add_parser(
        "bench", help="benchmark: every method on the same pairs at graded difficulty (tables, JSON, plots)"
    )
    p.add_argument(
        "--suite",
        default="default",
        choices=list(bench.SUITES),
        help="difficulty levels (docs/benchmarks.md); 'adt' runs only the --adt pairs",
    )
    p.add_argument("--pairs", type=int, default=10, help="synthetic pairs per difficulty level")
    p.add_argument("--seed", type=int, default=1000, help="seed of the first pair (pairs use seed, seed+1, ...)")
    p.add_argument(
        "--methods", help="comma-separated subset of the methods (default: all; see prose.eval.bench.METHODS)"
    )
    p.add_argument("--adt", help="folder of real pairs: every pair.json under it (docs/benchmarks.md)")
    p.add_argument(
        "--out", default="bench-out", help="folder for bench.json, bench.md, the plots and the rendered pairs"
    )
    p.add_argument("--keep", action="store_true", help="keep the rendered pairs")
    p.add_argument("--synth-options", help="JSON SynthConfig overrides applied on top of every level")
    p.add_argument("-q", "--quiet", action="store_true", help="no stage progress on stderr (the per-pair lines stay)")
    _add_config_args(p)
    p.set_defaults(func=bench.run_bench)
    p = sub.add_parser(
        "bench-correspondence",
        help="ablation of the VLM correspondence stage with the simulated VLM: NP/NR/F1/CR and RR per variant",
    )
    p.add_argument("--pairs", type=int, default=20)
    p.add_argument("--seed", type=int, default=1000, help="seed of the first pair (pairs use seed, seed+1, ...)")
    p.add_argument("--out", default="bench-vlm-out", help="folder for the JSON report and the rendered pairs")
    p.add_argument("--keep", action="store_true", help="keep the rendered pairs (a later run reuses them)")
    p.add_argument("--rows", help="comma-separated subset of the ablation rows (default: all)")
    p.add_argument("--synth-options", help="JSON SynthConfig overrides for every pair")
    _add_config_args(p)
    p.set_defaults(func=bench_correspondence.run_bench)
    _add_config_args(add_bench_registration(sub))
    _add_config_args(add_bench_scale(sub))


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The ``prose`` parser. ``command``: the subcommand about to run, if known; the plugin
    commands (``serve`` and ``worker``, from the service and the workers: docs/service.md) are
    loaded only when it is none of the built-in ones, since importing the service costs about
    2 s of CPU that ``prose register`` has no use for."""
    parser = argparse.ArgumentParser(prog="prose", description="PROSE: register two captures of the same indoor space.")
    sub = parser.add_subparsers(dest="command", required=True)
    _add_pair_commands(sub)
    _add_data_commands(sub)
    _add_bench_commands(sub)
    _add_submit_command(sub)
    if command is None or command not in sub.choices:
        add_plugin_commands(sub)
    return parser


def _add_submit_command(sub) -> None:
    p = sub.add_parser("submit", help="register SOURCE onto REFERENCE through a running service")
    p.add_argument("reference")
    p.add_argument("source")
    p.add_argument("--url", default="http://127.0.0.1:8000")
    p.add_argument("--options", help="JSON object: a partial configuration, as --config takes")
    p.add_argument("--preset", choices=sorted(PRESETS), help="named configuration preset (sent as options.preset)")
    p.add_argument("-o", "--output", default="-", help="result JSON path ('-' = stdout)")
    p.add_argument("--report", help="also fetch the job's HTML report (GET /jobs/{id}/report) into this file")
    p.add_argument("-q", "--quiet", action="store_true", help="no progress on stderr")
    p.set_defaults(func=cmd_submit)


def cmd_submit(args: argparse.Namespace) -> int:
    try:
        with Client(args.url, api_key=os.environ.get("PROSE_API_KEY")) as client:
            options = json_object(args.options, "--options")
            if args.preset:
                options = {"preset": args.preset, **options}
            job = client.submit(args.reference, args.source, options=options)
            if not args.quiet:
                print(f"submitted {job['id']}; following its progress", file=sys.stderr)
            display = _display(args, 0, f"job {job['id']}")
            try:
                client.wait(job["id"], on_status=JobFollower(display))
            finally:
                display.close()
            doc = client.result(job["id"])
            if args.report:
                _write_report(args.report, client.report(job["id"]))
    except ServiceError as exc:
        print(f"prose: error: {exc}", file=sys.stderr)
        return 1
    text = json.dumps(doc, indent=1)
    if args.output == "-":
        print(text)
    else:
        Path(args.output).write_text(text + "\n")
        print(f"{'valid' if doc['valid'] else 'INVALID (' + str(doc['reason']) + ')'}; wrote {args.output}")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    reuse_freed_memory()  # for the commands that run stages (prose.allocator); the others allocate little
    args = build_parser(next((a for a in argv if not a.startswith("-")), None)).parse_args(argv)
    try:
        return args.func(args)
    except (CaptureError, ConfigError, FileExistsError) as exc:
        print(f"prose: error: {exc}", file=sys.stderr)
        return 2
    except (SegmentationError, VLMError) as exc:
        # A stage that could not do its work (a VLM that stayed unreachable, no usable names):
        # the input was acceptable, so a different status than for bad input.
        print(f"prose: error: {exc}", file=sys.stderr)
        return 3


if __name__ == "__main__":
    sys.exit(main())
