"""The command line: `python -m pipeline <run|stage|report|calib|export|score|batch> ...`.

It only parses arguments and calls pipeline.run, pipeline.report, calib.<kind>, pipeline.export and
pipeline.score (hloc's thin __main__). Stage modules are imported only for the command
that needs them, so `--help` is fast and a missing stage is a clear error.

Exit codes: 0 success; 2 a user error (CaptureError, StageError, a bad flag), printed
as one message without a traceback; 1 an internal error (a bug: the traceback is shown).
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import datetime
import inspect
import logging
import os
import sys
import textwrap
import traceback
from pathlib import Path
from typing import Sequence

from core.errors import CaptureError, StageError
from .run import CALIB_KINDS, STAGES, StageMissing
# Flags every stage command has; a Conf field of the same name is reachable by --set only.
RESERVED = {"out", "force", "preset", "set", "verbose", "quiet", "help", "data", "no_report", "no_export", "skip_bad"}

STAGE_HELP = {
    "linearize": "RAW photos (and brackets) -> linear/<view>.exr in photo units, linear Rec.709",
    "pose": "COLMAP structure from motion on the linearized photos -> pose/",
    "register": "the COLMAP model onto the scanned mesh's frame -> cameras.json",
    "gather": "per-normal radiance samples from every registered photo -> gather/samples.npz",
    "estimate": "material and lighting with error bars -> material.json, lighting.json, lighting.exr",
}
CALIB_HELP = {
    "intrinsics": ("ChArUco board photos + board.toml -> intrinsics JSON (COLMAP OPENCV model)",
                   "calib/charuco", "intrinsics.json"),
    "colour": ("a ColorChecker 24 photo -> 3x3 colour matrix JSON with Delta E 2000 per patch",
               "calib/colorchecker", "colour.json"),
    "probe": ("a mirror-ball photo (or bracket) + probe.toml -> lat-long lighting EXR, world frame",
              "calib/probe", "probe.exr"),
    "flatfield": ("photos of a uniform target -> per-pixel vignetting gain EXR",
                  "calib/flatfield", "flatfield.exr"),
}

log = logging.getLogger("pipeline")


class _Formatter(argparse.RawDescriptionHelpFormatter, argparse.ArgumentDefaultsHelpFormatter):
    """Keeps the examples' line breaks and shows defaults."""


def setup_logging(verbosity: int) -> None:
    """-q: warnings only (and no progress bars); default: progress info; -v: debug."""
    level = logging.WARNING if verbosity < 0 else logging.DEBUG if verbosity > 0 else logging.INFO
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)-7s %(name)s: %(message)s", "%H:%M:%S"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level)
    # Third-party debug chatter (font lookup, plugin scans) drowns the pipeline's own at -v.
    for noisy in ("matplotlib", "PIL", "asyncio", "urllib3"):
        logging.getLogger(noisy).setLevel(max(level, logging.WARNING))
    logging.captureWarnings(True)
    # COLMAP logs through glog, which reads its threshold from the environment when
    # pycolmap is first imported (after this): its per-image INFO lines only at -v.
    glog = "0" if verbosity > 0 else "1" if verbosity == 0 else "2"
    os.environ.setdefault("GLOG_minloglevel", glog)


def field_docs(cls: type) -> dict[str, str]:
    """The docstring under each field of a dataclass (the nerfstudio habit), read from its
    source, for --help. Empty when the source is unavailable."""
    docs = {}
    # A stage's Conf may extend a floor's options (linearize's extends DevelopConf): the
    # bases' fields first, so that a subclass's own docstring wins.
    for base in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(base):
            continue
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(base)))
        except (OSError, TypeError, SyntaxError):
            continue
        body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
        for node, nxt in zip(body, body[1:]):
            if (isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name)
                    and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
                    and isinstance(nxt.value.value, str)):
                docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def _common(parser: argparse.ArgumentParser) -> None:
    g = parser.add_argument_group("output")
    g.add_argument("-v", "--verbose", action="count", default=0, help="more log lines (debug)")
    g.add_argument("-q", "--quiet", action="count", default=0, help="warnings and errors only, no progress bars")


def _options(parser: argparse.ArgumentParser, single: str | None) -> None:
    example = f"{single}.<option>=<value> or <option>=<value>" if single else "<stage>.<option>=<value>"
    parser.add_argument("--preset", metavar="NAME", help="named option preset (each stage's PRESETS)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help=f"override a stage option: {example}; the value is read as TOML "
                             f"(numbers, true/false, [lists]) else as a string; wins over --preset "
                             f"and capture.toml [stages.<stage>]")
    parser.add_argument("--force", action="store_true", help="redo the stage(s) even when up to date")
    if single in (None, "linearize"):
        parser.add_argument("--skip-bad", action="store_true",
                            help="drop a photo that cannot be read or yields nothing (cut off, lens cap, wrong "
                                 "file), with a warning, instead of stopping with an error "
                                 "(linearize.skip_bad)")


def _stage_flags(parser: argparse.ArgumentParser, name: str) -> None:
    """One --<option> flag per field of stages.<name>.Conf (nested tables: --set only)."""
    from .run import stage_module

    try:
        module = stage_module(name)
    except StageMissing as exc:
        parser.epilog = (parser.epilog or "") + f"\nNOTE: {exc}\n"
        return
    docs = field_docs(module.Conf)
    default = module.Conf()
    g = parser.add_argument_group(f"{name} options (stages.{name}.Conf; presets: "
                                  f"{', '.join(module.PRESETS) or 'none'})")
    for f in dataclasses.fields(module.Conf):
        if f.name in RESERVED or dataclasses.is_dataclass(getattr(default, f.name)):
            continue
        g.add_argument(f"--{f.name.replace('_', '-')}", dest=f"opt__{f.name}", metavar="VALUE",
                       default=argparse.SUPPRESS,
                       help=f"{docs.get(f.name, '')} (default: {getattr(default, f.name)!r})".strip()
                       .replace("%", "%%"))


def build_parser(argv: Sequence[str] = ()) -> argparse.ArgumentParser:
    """The argument parser; stage flags are added only for the stage named in `argv`."""
    parser = argparse.ArgumentParser(
        prog="python -m pipeline", formatter_class=_Formatter,
        description="Photos of a scanned object -> its BRDF (lambert+beckmann) and the distant "
                    "lighting, with error bars (Ramamoorthi & Hanrahan 2001).",
        epilog=textwrap.dedent("""\
            examples:
              python -m pipeline run fixtures/captures/default            # everything, into runs/default
              python -m pipeline run DATA --out runs/mine --preset fast --set gather.budget=100000
              python -m pipeline gather DATA --out runs/mine --force      # redo one stage
              python -m pipeline report runs/mine                         # rebuild report.html
              python -m pipeline calib intrinsics DATA/calib/charuco --out intrinsics.json
              python -m pipeline score runs/default fixtures/truth/default.json

            exit codes: 0 success, 2 user error (bad capture or option), 1 internal error"""))
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("run", formatter_class=_Formatter, help="run every stage, then write run.json and report.html",
                       description="Run calibration (when DATA has calib/), then "
                                   + ", ".join(STAGES) + ", then the report. A stage whose inputs and "
                                   "options are unchanged is skipped; a killed run, started again, "
                                   "completes. Nothing is written outside OUT.",
                       epilog=textwrap.dedent("""\
                           examples:
                             python -m pipeline run fixtures/captures/default
                             python -m pipeline run DATA --out runs/mine --set estimate.max_fit_samples=3000 -v
                             make run DATA=DATA OUT=runs/mine

                           each stage's options: python -m pipeline <stage> --help; in capture.toml:
                             [stages.gather]
                             budget = 100000"""))
    p.add_argument("data", metavar="DATA", help="capture directory (CAPTURE.md)")
    p.add_argument("--out", metavar="OUT", help="run directory (default: runs/<name of DATA>)")
    p.add_argument("--no-report", action="store_true", help="skip report.html")
    p.add_argument("--no-export", action="store_true",
                   help="skip OUT/export/ (Mitsuba, glTF, MERL, Blender; `python -m pipeline export` writes it later)")
    _options(p, None)
    _common(p)
    p.set_defaults(func=cmd_run)

    wanted = argv[0] if argv else None
    for name in STAGES:
        p = sub.add_parser(name, formatter_class=_Formatter, help=STAGE_HELP[name],
                           description=f"{STAGE_HELP[name]}. Reads the previous stages' outputs in "
                                       f"OUT; skipped when up to date unless --force.",
                           epilog=textwrap.dedent(f"""\
                               example:
                                 python -m pipeline {name} fixtures/captures/default --out runs/default --force
                                 python -m pipeline {name} DATA --out OUT --set <option>=<value>"""))
        p.add_argument("data", metavar="DATA", help="capture directory (CAPTURE.md)")
        p.add_argument("--out", metavar="OUT", help="run directory (default: runs/<name of DATA>)")
        _options(p, name)
        _common(p)
        if name == wanted:
            _stage_flags(p, name)
        p.set_defaults(func=cmd_stage, stage=name)

    p = sub.add_parser("report", formatter_class=_Formatter, help="(re)write OUT/report.html from a run directory",
                       description="Write a self-contained OUT/report.html (images inlined) from the "
                                   "files of a run directory.",
                       epilog="example:\n  python -m pipeline report runs/default")
    p.add_argument("out", metavar="OUT", help="run directory")
    _common(p)
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("calib", formatter_class=_Formatter, help="camera calibrations: " + ", ".join(CALIB_KINDS),
                       description="Calibrations of CAPTURE.md; `make run` runs them into OUT/calib/ "
                                   "when the capture carries calib/<folder>.",
                       epilog="examples:\n" + "\n".join(
                           f"  python -m pipeline calib {k} DATA/{f} --out {o}" for k, (_, f, o) in CALIB_HELP.items()))
    csub = p.add_subparsers(dest="kind", metavar="KIND", required=True)
    for kind in CALIB_KINDS:
        text, folder, out = CALIB_HELP[kind]
        c = csub.add_parser(kind, formatter_class=_Formatter, help=text, description=text,
                            epilog=f"example:\n  python -m pipeline calib {kind} DATA/{folder} --out {out}")
        c.add_argument("input", metavar="DIR", help=f"the calibration folder (DATA/{folder})")
        c.add_argument("--out", metavar="FILE", required=True, help=f"output file (e.g. {out})")
        _common(c)
        c.set_defaults(func=cmd_calib)

    p = sub.add_parser("export", formatter_class=_Formatter,
                       help="a finished run's material and lighting as Mitsuba 3, glTF 2.0, MERL and Blender files",
                       description="Export a finished run: a Mitsuba 3 scene (meshes, every registered camera, "
                                   "the lighting, the BSDF), glTF 2.0 (mesh + metallic-roughness material with "
                                   "KHR_materials_ior/specular, fitted to lambert+beckmann), a MERL binary BRDF "
                                   "table, and the lighting map in Blender's Environment Texture orientation. "
                                   "`make run` writes them all into OUT/export/.",
                       epilog=textwrap.dedent("""\
                           examples:
                             python -m pipeline export runs/default --to all
                             python -m pipeline export runs/default --to gltf,merl --out /tmp/mat
                             python -m pipeline export runs/default --to mitsuba --data path/to/capture"""))
    p.add_argument("run", metavar="RUN", help="a finished run directory")
    p.add_argument("--to", default="all", metavar="TARGETS",
                   help="mitsuba, gltf, merl, blender, comma-separated, or all")
    p.add_argument("--out", metavar="DIR", help="output folder (default: RUN/export)")
    p.add_argument("--data", metavar="DATA", help="the capture directory, when it moved since the run "
                                                  "(default: the one run.json names)")
    p.add_argument("--force", action="store_true", help="write again even when up to date")
    _common(p)
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("batch", formatter_class=_Formatter,
                       help="many captures on Dask distributed -> a material library (index.html)",
                       description="Run every capture of CATALOG (TOML or CSV) into "
                                   "LIBRARY/<name>/ as Dask tasks, on a local cluster or "
                                   "--scheduler's; a failing capture is recorded and the others go "
                                   "on; started again, what is done is skipped. Writes "
                                   "LIBRARY/library.json and LIBRARY/index.html.",
                       epilog=textwrap.dedent("""\
                           examples:
                             python -m pipeline batch catalog.toml --out library --workers 2
                             python -m pipeline batch cat.csv --out lib --scheduler tcp://host:8786

                           catalog.toml:
                             [defaults]
                             preset = "fast"
                             [[capture]]
                             path = "captures/mug"          # relative to the catalog's folder
                             set = ["gather.budget=100000"]
                           catalog.csv: a header row (path,name,preset,set,skip_bad,export), one row
                           per capture, several set values separated by ';'

                           exit codes: 0 every capture complete, 2 one failed (see index.html),
                           1 an internal error"""))
    p.add_argument("catalog", metavar="CATALOG", help="TOML or CSV list of capture directories")
    p.add_argument("--out", metavar="LIBRARY", required=True,
                   help="library folder: a run directory per capture")
    p.add_argument("--scheduler", metavar="ADDRESS",
                   help="a running Dask scheduler; without it, a local cluster")
    p.add_argument("--workers", type=int, metavar="N",
                   help="the local cluster's worker processes; without it, one per core")
    _common(p)
    p.set_defaults(func=cmd_batch)

    p = sub.add_parser("score", formatter_class=_Formatter, help="errors of a run against a fixture's truth",
                       description="Score a run directory against a truth file: material (relative %), "
                                   "lighting (relative L2 up to order 2), cameras (degrees, fraction of size).",
                       epilog="example:\n  python -m pipeline score runs/default fixtures/truth/default.json")
    p.add_argument("run", metavar="RUN", help="run directory")
    p.add_argument("truth", metavar="TRUTH", help="truth JSON (fixtures/truth/<capture>.json)")
    p.add_argument("--json", metavar="FILE", help="also write the scores to this JSON file")
    _common(p)
    p.set_defaults(func=cmd_score)
    return parser


def _default_out(data: str) -> Path:
    return Path("runs") / Path(data).resolve().name


def _options_from(args: argparse.Namespace, single: str | None):
    from .run import Options, parse_sets, parse_value

    sets = list(args.set)
    if single is not None:
        sets = [s if s.split("=", 1)[0].split(".", 1)[0] in STAGES else f"{single}.{s}" for s in sets]
    flags = parse_sets(sets)
    if single is not None:
        for key, value in vars(args).items():
            if key.startswith("opt__"):
                flags.setdefault(single, {})[key[5:]] = parse_value(value)
    if getattr(args, "skip_bad", False):
        flags.setdefault("linearize", {})["skip_bad"] = True
    return Options(preset=args.preset, flags=flags)


def cmd_run(args: argparse.Namespace) -> int:
    from .run import run_pipeline, summary_table

    out = Path(args.out) if args.out else _default_out(args.data)
    started = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    try:
        run = run_pipeline(args.data, out, _options_from(args, None), force=args.force,
                           report=not args.no_report, command=sys.argv, export=not args.no_export)
    except (CaptureError, StageError):
        _summary_of_failed_run(out, started)
        raise
    print(summary_table(run, out))
    return 0


def _summary_of_failed_run(out: Path, started: str) -> None:
    """The table of what a failed run did, when it got as far as writing run.json (an
    older run.json, from before `started`, is not this run's)."""
    from core.files import read_json
    from .run import run_json_path, summary_table

    path = run_json_path(out)
    if path.is_file():
        run = read_json(path)
        if run.get("status") == "failed" and str(run.get("started", "")) >= started:
            print(summary_table(run, out))


def cmd_stage(args: argparse.Namespace) -> int:
    from .run import run_single_stage, summary_table

    out = Path(args.out) if args.out else _default_out(args.data)
    run = run_single_stage(args.stage, args.data, out, _options_from(args, args.stage),
                           force=args.force, command=sys.argv)
    print(summary_table({**run, "stages": {args.stage: run["stages"][args.stage]}}, out))
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from .report import write_report

    path = write_report(Path(args.out))
    print(path)
    return 0


def cmd_calib(args: argparse.Namespace) -> int:
    from .run import calibrate_one

    out = Path(args.out)
    summary = calibrate_one(args.kind, Path(args.input), out)
    for key, value in summary.items():
        if isinstance(value, (int, float, str, bool)):
            print(f"{key}: {value}")
    print(out)
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from .export import export_run, parse_targets

    result = export_run(Path(args.run), parse_targets(args.to), Path(args.out) if args.out else None,
                        data=args.data, force=args.force)
    out = Path(args.out) if args.out else Path(args.run) / "export"
    for name, path in result.outputs.items():
        print(f"{name}: {out / path}")
    for w in result.warnings:
        print(f"warning: {w}")
    return 0


def cmd_batch(args: argparse.Namespace) -> int:
    from .batch import run_batch, summary_table

    result = run_batch(args.catalog, args.out, args.scheduler, args.workers, command=sys.argv)
    print(summary_table(result))
    if result.failed:
        print(f"error: {len(result.failed)} capture(s) failed: "
              + "; ".join(f"{r['name']} ({(r['error'] or {}).get('message', r['status'])[:200]})"
                          for r in result.failed)
              + ". Fix them and run the same command again: finished stages are skipped.",
              file=sys.stderr)
        return 1 if result.internal else 2
    return 0


def cmd_score(args: argparse.Namespace) -> int:
    try:
        from . import score
    except ModuleNotFoundError as exc:
        if exc.name == "pipeline.score":
            raise StageMissing("the scorer pipeline/score.py is not installed in this checkout") from None
        raise
    return int(score.main([args.run, args.truth, *(["--json", args.json] if args.json else [])]) or 0)


def main(argv: Sequence[str] | None = None) -> int:
    """Parse `argv` (default sys.argv[1:]), run the command, return the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    args = build_parser(argv).parse_args(argv)
    setup_logging(args.verbose - args.quiet)
    try:
        return args.func(args)
    except (CaptureError, StageError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except StageMissing as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted; run the same command again to resume", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader of our output went away (`... | head`): not an error of ours. Point stdout
        # at devnull so that the interpreter's own flush at exit does not raise again.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    except Exception:
        traceback.print_exc()
        print("internal error (a bug, not your data): please report it with the traceback above",
              file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
