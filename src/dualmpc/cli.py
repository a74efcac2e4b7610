"""The ``dualmpc`` command: wiring only (config -> study -> results -> figures -> report)."""

from __future__ import annotations

import argparse
import contextlib
import os
import shlex
import signal
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from dualmpc._files import check_writable_folder, remove_stale_temps, signal_handler, write_text_atomic
from dualmpc._runtime import default_threads
from dualmpc.exceptions import ConfigError, DualMPCError, Terminated

__all__ = ["main"]

DEFAULT_OUT = Path("results") / "paper"


def _positive_int(name: str) -> Any:
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name}: expected a positive integer, found {text!r}") from None
        if value < 1:
            raise argparse.ArgumentTypeError(f"{name}: expected a positive integer, found {value}")
        return value

    return parse


def _sizes(text: str) -> list[tuple[int, int]]:
    """``"2x1,3x2"`` -> ``[(2, 1), (3, 2)]`` (the --sizes of the many_systems preset)."""
    out = []
    for part in text.split(","):
        n, sep, m = part.strip().partition("x")
        if not sep or not n.isdigit() or not m.isdigit() or int(n) < 1 or int(m) < 1:
            raise argparse.ArgumentTypeError(
                f"--sizes: expected NxM[,NxM...] with positive integers (e.g. 2x1,3x2), found {text!r}"
            )
        out.append((int(n), int(m)))
    return out


def _nonneg_int(name: str) -> Any:
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name}: expected a non-negative integer, found {text!r}") from None
        if value < 0:
            raise argparse.ArgumentTypeError(f"{name}: expected a non-negative integer, found {value}")
        return value

    return parse


def _nonneg_float(name: str) -> Any:
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name}: expected a number >= 0, found {text!r}") from None
        if not value >= 0 or value == float("inf"):
            raise argparse.ArgumentTypeError(f"{name}: expected a finite number >= 0, found {text}")
        return value

    return parse


def _method_list(text: str) -> list[str]:
    names = [t.strip() for t in text.split(",")]
    if not all(names):
        raise argparse.ArgumentTypeError(f"--methods: expected comma-separated method names or 'all', found {text!r}")
    return names


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="dualmpc",
        description="Dual MPC and the separation principle: reproduce the paper's study, plot and report.",
    )
    sub = p.add_subparsers(dest="command", required=True)
    pp = sub.add_parser(
        "paper", help="run the paper's study (learning + post-learning), write results, figures, report"
    )
    pp.add_argument("--episodes", type=_positive_int("--episodes"), help="Monte Carlo episodes E (paper: 20)")
    pp.add_argument("--steps", type=_positive_int("--steps"), help="time steps T per episode (paper: 100)")
    pp.add_argument("--seed", type=_nonneg_int("--seed"), help="root seed of the noise (default 0)")
    pp.add_argument("--alpha", type=_nonneg_float("--alpha"), help="exploration weight alpha (paper: 1)")
    pp.add_argument(
        "--methods",
        type=_method_list,
        help="applied methods, comma-separated, or 'all' (paper: dual,ce,oracle; also ce_excite, thompson, "
        "dual_horizon, and bayes_optimal for a scalar system with a known a)",
    )
    pp.add_argument("--config", type=Path, help="TOML configuration (see `dualmpc config`)")
    pp.add_argument(
        "--system",
        help="start from a registered benchmark's preset (dualmpc.model.systems.SYSTEMS) or a study preset "
        "(dualmpc.study.config.STUDY_PRESETS: paper_constrained, paper_constrained_hard) instead of the paper's",
    )
    pp.add_argument("--out", type=Path, default=DEFAULT_OUT, help=f"output folder (default ./{DEFAULT_OUT})")
    pp.add_argument("--no-figures", action="store_true", help="skip the figures")
    form = pp.add_mutually_exclusive_group()
    form.add_argument(
        "--summary",
        action="store_true",
        help="keep per-time statistics over episodes instead of every trace (default above 2000 episodes)",
    )
    form.add_argument("--full", action="store_true", help="keep every trace, however many episodes")
    pp.add_argument("--backend", choices=("auto", "numba", "numpy"), default="auto", help="compute backend")
    pp.add_argument("--threads", type=_positive_int("--threads"), help="threads of the compiled kernels")
    pp.add_argument(
        "--sensitivity",
        action="store_true",
        help="add the exact covariance sensitivity G_exact and its flags to the results (study.sensitivity; full form)",
    )
    pl = sub.add_parser("plot", help="redo the figures from a results file")
    pl.add_argument("file", type=Path)
    pl.add_argument("--out", type=Path, help="output folder (default: the file's folder)")
    pr = sub.add_parser("report", help="redo the reproduction report from a results file")
    pr.add_argument("file", type=Path)
    pr.add_argument("--out", type=Path, help="output folder (default: the file's folder)")
    pc = sub.add_parser("config", help="print the paper preset as TOML, to start a config from")
    pc.add_argument(
        "--system",
        help="print this benchmark's or study preset's configuration instead (e.g. paper_constrained)",
    )
    sw = sub.add_parser(
        "sweep",
        help="run (or resume) a parameter sweep: a grid or list over config fields, each point a study",
        description="Run or resume a parameter sweep (see docs/sweeps.md). Finished units are kept "
        "in the output folder; the same command again computes only what is missing.",
    )
    what = sw.add_mutually_exclusive_group(required=True)
    what.add_argument("--config", type=Path, help="sweep TOML: study tables plus a [sweep] table")
    what.add_argument(
        "--preset",
        choices=("alpha", "many_systems"),
        help="built-in sweep: alpha = 1e-6 .. 1 (13 log-spaced values), or many_systems (K random systems, each "
        "at 0.1, 0.5, 0.9 of its largest convex alpha and at alpha = 1)",
    )
    sw.add_argument(
        "--systems", type=_positive_int("--systems"), help="many_systems: the number K of random systems (default 100)"
    )
    sw.add_argument(
        "--sizes",
        type=_sizes,
        help="many_systems: the (n, m) mix, cycled over the systems, as NxM[,NxM...] (default 2x1,3x2)",
    )
    sw.add_argument(
        "--system-seed",
        type=_nonneg_int("--system-seed"),
        help="many_systems: root seed of the systems and of the studies' noise (default 0)",
    )
    sw.add_argument("--episodes", type=_positive_int("--episodes"), help="episodes E of every point's study")
    sw.add_argument("--steps", type=_positive_int("--steps"), help="time steps T of every point's study")
    sw.add_argument("--chunk-episodes", type=_positive_int("--chunk-episodes"), help="episodes per work unit")
    sw.add_argument("--out", type=Path, help="output folder (default: [sweep] out, else ./results/sweep)")
    sw.add_argument(
        "--scheduler",
        default="processes",
        help="'processes' (local pool, default), 'serial', 'local' (Dask LocalCluster) or 'tcp://HOST:8786' (Dask)",
    )
    sw.add_argument("--workers", type=_positive_int("--workers"), help="worker processes (default: usable cores)")
    sw.add_argument("--no-figures", action="store_true", help="skip the alpha figure")
    sw.add_argument(
        "--allow-version-change",
        action="store_true",
        help="resume although the finished units were computed with other versions of dualmpc, numpy, numba or "
        "Python (mixes units of different code; recorded in manifest.json)",
    )
    sw.add_argument(
        "--partial",
        action="store_true",
        help="compute nothing: merge the finished units into sweep_partial.nc, labelled partial",
    )
    return p


def _all_methods(cfg: Any) -> list[str]:
    """``--methods all``: every method for any system, and ``bayes_optimal`` where the study poses its problem."""
    from dualmpc.study.methods import GENERAL_METHODS

    try:
        cfg.bayes_solution_inputs()
    except ConfigError:
        return list(GENERAL_METHODS)
    return [*GENERAL_METHODS, "bayes_optimal"]


def _cmd_paper(args: argparse.Namespace, argv: Sequence[str]) -> int:
    from dualmpc.study.config import load_config, paper_config, preset_config

    t_start = time.perf_counter()
    base = preset_config(args.system) if args.system is not None else None
    if args.config is not None:
        cfg = load_config(args.config, base=base)
    else:
        cfg = paper_config() if base is None else base
    changes = {k: getattr(args, k) for k in ("episodes", "steps", "seed", "alpha") if getattr(args, k) is not None}
    if args.methods is not None:
        changes["methods"] = _all_methods(cfg) if args.methods == ["all"] else args.methods
    if args.sensitivity:
        changes["sensitivity"] = True
    if changes:
        cfg = cfg.replace(**changes)
    out: Path = args.out
    default_threads()  # a bad DUALMPC_THREADS fails here, not only once a compiled kernel runs
    check_writable_folder(out)
    _remove_stale_temps(out)

    from dualmpc.results.io import write_results
    from dualmpc.study.run import SUMMARY_THRESHOLD, run_study

    # G_exact needs every logged belief: the full form, unless --summary asks otherwise (run_study refuses that)
    summary = args.summary or (not args.full and not cfg.study.sensitivity and cfg.study.episodes > SUMMARY_THRESHOLD)
    if summary and not args.summary:
        print(
            f"{cfg.study.episodes} episodes > {SUMMARY_THRESHOLD}: keeping per-time statistics over episodes "
            "(summary form; --full keeps every trace)",
            file=sys.stderr,
        )
    command = "dualmpc " + " ".join(shlex.quote(a) for a in argv)
    from dualmpc.results.io import check_attrs_writable

    check_attrs_writable({"command": command})  # e.g. undecodable bytes in an argument: fail now, not after the study
    bar = _progress_bar(total=cfg.study.episodes)

    def progress(done: int, total: int) -> None:
        if bar is not None:
            bar.n = done
            bar.refresh()

    try:
        ds = run_study(cfg, progress=progress, summary=summary, backend=args.backend, threads=args.threads)
    finally:
        if bar is not None:
            bar.close()
    t_study = time.perf_counter()
    ds.attrs["command"] = command
    wait_figures = None
    if not args.no_figures:
        from dualmpc.plots.paper import start_figures

        wait_figures = start_figures(ds, out)  # rendered in forked processes while the files below are written
    try:
        res_path = write_results(ds, out / "results.nc")
        write_text_atomic(out / "config.toml", cfg.to_toml())
        report_path = _write_report(ds, out, command)
    finally:
        figures = wait_figures() if wait_figures is not None else []
    if not args.no_figures:
        figures += _bayes_figure(cfg, out)
    written = [res_path, out / "config.toml", *figures, report_path]
    t_end = time.perf_counter()
    _print_summary(ds, written, timings={"study": t_study - t_start, "total": t_end - t_start})
    return 0


def _bayes_figure(cfg: Any, out: Path) -> list[Path]:
    """``fig_bayes_policy`` (D-BAYES-OPTIMAL) for a study that applied ``bayes_optimal``; none otherwise."""
    if "bayes_optimal" not in cfg.study.methods:
        return []
    from dualmpc.analysis.yardstick import policy_curves
    from dualmpc.plots.bayes import save_bayes_figure

    return save_bayes_figure(policy_curves(cfg), out)


def _cmd_sweep(args: argparse.Namespace, argv: Sequence[str]) -> int:
    from dualmpc.plots.sweep import is_alpha_sweep, save_alpha_figure
    from dualmpc.sweep import (
        RESULT_FILE,
        SweepProgress,
        alpha_preset,
        check_scheduler,
        collect_sweep,
        load_sweep_config,
        many_systems_preset,
        render_sweep_report,
        run_sweep,
    )

    t_start = time.perf_counter()
    given = [opt for opt, key in (("--systems", "systems"), ("--sizes", "sizes"), ("--system-seed", "system_seed"))
             if getattr(args, key) is not None]  # fmt: skip
    if given and args.preset != "many_systems":
        raise ConfigError(f"{given[0]}: expected only with --preset many_systems, found it with "
                          f"{'--preset ' + args.preset if args.preset else '--config'}")  # fmt: skip
    if args.config is not None:
        sweep = load_sweep_config(args.config)
    elif args.preset == "many_systems":
        opts = {k: getattr(args, a) for k, a in (("systems", "systems"), ("sizes", "sizes"), ("seed", "system_seed"))
                if getattr(args, a) is not None}  # fmt: skip
        # --episodes and --steps go in here, so that the base config is built once
        sweep = many_systems_preset(episodes=args.episodes, steps=args.steps, **opts)
    else:
        sweep = alpha_preset()
    changes = {k: getattr(args, k) for k in ("episodes", "steps") if getattr(args, k) is not None}
    if args.preset == "many_systems":
        changes = {}  # already in the preset
    if changes or args.chunk_episodes is not None:
        sweep = sweep.replace(chunk_episodes=args.chunk_episodes, **changes)
    check_scheduler(args.scheduler)  # a bad --scheduler fails before the output folder is made
    default_threads()  # so does a bad DUALMPC_THREADS (the workers inherit it)
    out: Path = args.out if args.out is not None else Path(sweep.out or Path("results") / "sweep")
    check_writable_folder(out)
    _remove_stale_temps(out, out / "units")
    command = "dualmpc " + " ".join(shlex.quote(a) for a in argv)
    units = len(sweep.units())
    print(f"sweep: {len(sweep.points)} points x {sweep.base.study.episodes} episodes, {units} units -> {out}",
          file=sys.stderr)  # fmt: skip
    if args.partial:
        ds = collect_sweep(out, allow_partial=True, command=command, sweep=sweep)
    else:
        bar = None
        if sys.stderr.isatty():
            from tqdm import tqdm

            bar = tqdm(total=units, desc="sweep units", unit="unit", file=sys.stderr, dynamic_ncols=True)

        def progress(p: SweepProgress) -> None:
            if bar is not None:
                bar.n = p.units_done
                bar.set_postfix_str(f"points {p.points_done}/{p.points_total}", refresh=False)
                bar.refresh()

        def log(line: str) -> None:
            (bar.write if bar is not None else print)(f"sweep: {line}", file=sys.stderr)

        try:
            ds = run_sweep(
                sweep, out=out, scheduler=args.scheduler, workers=args.workers, progress=progress, log=log,
                command=command, allow_version_change=args.allow_version_change,
            )  # fmt: skip
        except KeyboardInterrupt as exc:
            if bar is not None:
                bar.close()
            print(
                f"dualmpc: {_interrupted(exc)}; finished units are kept in {out}; run the same command again to resume",
                file=sys.stderr,
            )
            return _interrupt_code(exc)
        finally:
            if bar is not None:
                bar.close()
    t_sweep = time.perf_counter()
    written = [out / (RESULT_FILE if ds.attrs["complete"] else "sweep_partial.nc")]
    report = out / "sweep_report.md"
    write_text_atomic(report, render_sweep_report(ds, command=command))
    written.append(report)
    if not args.no_figures and is_alpha_sweep(ds):
        written += save_alpha_figure(ds, out)
    if not ds.attrs["complete"]:
        print(f"PARTIAL: {ds.attrs['units_done']} of {ds.attrs['units_total']} units merged", file=sys.stderr)
    methods = [str(m) for m in ds["method"].values]
    if "dual" in methods and "ce" in methods:
        print("Where dual beats CE:")
        print(render_sweep_report(ds).split("## Where dual beats CE", 1)[-1].strip())
    for path in written:
        print(f"wrote {path}")
    print(f"sweep {t_sweep - t_start:.2f} s, total {time.perf_counter() - t_start:.2f} s")
    return 0


def _remove_stale_temps(*folders: Path) -> None:
    """Remove, and say so, the temporary files that killed runs left in the output folders."""
    for folder in folders:
        for path in remove_stale_temps(folder):
            print(f"dualmpc: removed {path}, a temporary file left by a run that was killed", file=sys.stderr)


def _interrupted(exc: BaseException) -> str:
    return "terminated (SIGTERM)" if isinstance(exc, Terminated) else "interrupted"


def _interrupt_code(exc: BaseException) -> int:
    """Exit code of an interrupted command: 128 + the signal number, as a shell reports it."""
    return 128 + (signal.SIGTERM if isinstance(exc, Terminated) else signal.SIGINT)


@contextlib.contextmanager
def _signal_handlers(*, exiting: bool) -> Iterator[None]:
    """SIGINT and SIGTERM raise (KeyboardInterrupt, Terminated) for the command's duration (main thread only).

    A SIGTERM otherwise kills the process at once, leaving a temporary file; the handler makes both
    signals run the same clean-up (:mod:`dualmpc._files`). Afterwards the previous handlers come back,
    except where the process ends with the command (``exiting``): there both signals are ignored from
    then on, since the work is done and its exit code decided (a late Ctrl-C would otherwise end the
    interpreter with a traceback of its own).
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    for sig, handler in old.items():
        if handler is not signal.SIG_IGN:  # a SIGINT ignored (a background job) stays ignored
            signal.signal(sig, signal_handler)
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, signal.SIG_IGN if exiting else handler)


def _progress_bar(total: int) -> Any:
    if not sys.stderr.isatty():
        return None
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover - tqdm is a dependency
        return None
    return tqdm(total=total, desc="episodes", unit="ep", leave=False, file=sys.stderr)


def _write_report(ds: Any, out: Path, command: str | None) -> Path:
    from dualmpc.analysis.report import render_markdown

    path = out / "report.md"
    write_text_atomic(path, render_markdown(ds, command=command))
    return path


def _print_tables(ds: Any) -> None:
    """The claims table and, where baselines beyond the paper ran, their comparisons."""
    from dualmpc.analysis.report import compare_methods, evaluate_claims, render_comparisons, render_table

    print(render_table(evaluate_claims(ds)))
    rows = compare_methods(ds)
    if rows:
        print()
        print(render_comparisons(rows))
    _print_divergence(ds)
    _print_unproved(ds)


def _print_divergence(ds: Any) -> None:
    """A line on stderr when episodes were stopped as diverged (D-DIVERGENCE): the numbers above leave them out."""
    from dualmpc.analysis.report import divergence_counts

    counts = divergence_counts(ds)
    learn = sum(counts.get("diverged", {}).values())
    post = sum(counts.get("post_diverged", {}).values())
    if learn or post:
        per = ", ".join(f"{m} {k}" for m, k in counts.get("diverged", {}).items() if k)
        print(
            f"dualmpc: {learn} learning episode(s) ({per or 'none'}) and {post} post-learning episode(s) stopped as "
            "diverged (study.divergence_bound); they are left out of every statistic above (report.md lists them)",
            file=sys.stderr,
        )


def _print_unproved(ds: Any) -> None:
    """A line on stderr when branch and bound left dual QPs at the node limit (D-GLOBAL-BNB), with the ways out."""
    from dualmpc.analysis.report import diagnostics

    diag = diagnostics(ds)
    g = diag.get("global_solves")
    if g is not None and g["bnb_gap"]:
        count, largest = f"{g['bnb_gap']} of {g['nonconvex']}", g["largest_gap"]
    elif g is None and any(val > 0 for val in diag.get("unproved_fraction", {}).values()):
        count, largest = "some", diag["largest_gap"]
    else:
        return
    print(
        f"dualmpc: {count} non-convex dual QPs stopped at study.node_limit = {ds.attrs.get('node_limit', '?')} "
        f"nodes, not proved globally optimal (largest relative gap {largest:.3g}); their inputs are the best points "
        "found. Raise study.node_limit, shorten cost.N or lower study.alpha, or set study.nonconvex = 'clip' "
        "(convex QPs); report.md has the counts",
        file=sys.stderr,
    )


def _print_summary(ds: Any, written: list[Path], timings: dict[str, float] | None = None) -> None:
    _print_tables(ds)
    print()
    for path in written:
        print(f"wrote {path}")
    if timings:
        print(f"study {timings['study']:.2f} s, total {timings['total']:.2f} s")


def _cmd_plot(args: argparse.Namespace) -> int:
    from dualmpc.plots.paper import save_figures
    from dualmpc.results.io import STUDY_FORMS, read_results

    ds = read_results(args.file, forms=STUDY_FORMS)
    out = args.out if args.out is not None else args.file.parent
    check_writable_folder(out)
    written = save_figures(ds, out)
    if "config_toml" in ds.attrs:
        import tomllib

        from dualmpc.study.config import StudyConfig

        written += _bayes_figure(StudyConfig.from_dict(tomllib.loads(ds.attrs["config_toml"])), out)
    for path in written:
        print(f"wrote {path}")
    return 0


def _cmd_report(args: argparse.Namespace) -> int:
    from dualmpc.results.io import STUDY_FORMS, read_results

    ds = read_results(args.file, forms=STUDY_FORMS)
    out = args.out if args.out is not None else args.file.parent
    check_writable_folder(out)
    path = _write_report(ds, out, ds.attrs.get("command"))
    _print_tables(ds)
    print(f"wrote {path}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``dualmpc`` command; returns the exit code."""
    args_list = list(sys.argv[1:] if argv is None else argv)
    parser = _parser()
    args = parser.parse_args(args_list)
    exiting = argv is None
    try:
        with _signal_handlers(exiting=exiting):
            code = _run(parser, args, args_list)
    except KeyboardInterrupt as exc:  # a signal that came during the command's own clean-up, after _run's handler
        print(f"dualmpc: {_interrupted(exc)}", file=sys.stderr)
        code = _interrupt_code(exc)
    if exiting and code in (128 + signal.SIGINT, 128 + signal.SIGTERM):
        _exit_interrupted(code)
    return code


def _exit_interrupted(code: int) -> None:
    """End an interrupted command now, with ``code``, skipping the interpreter's teardown.

    Every file is already whole or removed (:mod:`dualmpc._files`) and every worker stopped; what the
    teardown would still do (join the threads and process pools of the aborted work, atexit handlers) can
    only wait on that work or, seen in the signal tests once, end the process by SIGINT (exit -2) instead of
    with its exit code.
    """
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(code)


def _run(parser: argparse.ArgumentParser, args: argparse.Namespace, args_list: list[str]) -> int:
    try:
        if args.command == "paper":
            return _cmd_paper(args, args_list)
        if args.command == "plot":
            return _cmd_plot(args)
        if args.command == "report":
            return _cmd_report(args)
        if args.command == "sweep":
            return _cmd_sweep(args, args_list)
        if args.command == "config":
            from dualmpc.study.config import paper_config, preset_config

            cfg = paper_config() if args.system is None else preset_config(args.system)
            sys.stdout.write(cfg.to_toml())
            return 0
    except DualMPCError as exc:
        print(f"dualmpc: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as exc:
        print(f"dualmpc: {_interrupted(exc)}; no partial results file was written", file=sys.stderr)
        return _interrupt_code(exc)
    parser.error(f"unknown command {args.command!r}")  # pragma: no cover
    return 2  # pragma: no cover


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
