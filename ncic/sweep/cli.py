"""``ncic sweep CONFIG --grid KEY=V1,V2 ...`` and ``ncic sweep plot DIR --x KEY --y METRIC``.

Exit codes: 0 every point has a result (``ok``, ``fault`` or ``unstable``: design outcomes, in
the table); 1 some run could not run (status ``error``; a re-run retries it); 2 bad input (a
key, a value, an option) before any run starts; 130 interrupted by Ctrl-C (what finished is
kept; re-run to resume).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from ncic.config import ConfigError
from ncic.report import reporter

_EPILOG = """examples:
  ncic sweep config/paper/fig05_contact_ncic_Ko.yaml --grid controller.spheres[0].Ko=50,100,200,300 \\
      --grid controller.spheres[0].Bo=10,50,90 --sort max_ee_deviation
  ncic sweep CONFIG --samples 64 --range controller.spheres[0].Ko=50:300 --range controller.spheres[0].Bo=5:100
  ncic sweep CONFIG --grid ... --scheduler tcp://10.0.0.5:8786     # an existing Dask cluster
  ncic sweep plot sweeps/fig05_contact_ncic_Ko --x controller.spheres[0].Ko --y max_ee_deviation \\
      --hue controller.spheres[0].Bo
"""


def register_sweep_command(sub) -> None:
    """Add ``sweep`` (and ``sweep plot``) to the ``ncic`` subcommands."""
    from ncic.cli import _Parser

    cmd = sub.add_parser("sweep", help="design sweep: many runs of one config on Dask; `ncic sweep plot DIR` draws it",
                         description="Run a grid, zip or quasi-random sample of --set overrides of CONFIG on Dask "
                                     "distributed; write DIR/results.csv and results.json; resume on re-run.",
                         epilog=_EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    cmd.add_argument("config", help="YAML run configuration")
    cmd.add_argument("--grid", action="append", default=[], metavar="KEY=V1,V2,...",
                     help="values of one key (YAML, commas inside [..] kept); grids multiply")
    cmd.add_argument("--zip", action="store_true", help="pair the --grid values element-wise instead")
    cmd.add_argument("--samples", type=int, default=0, metavar="N", help="N quasi-random (Halton) points over --range")
    cmd.add_argument("--range", action="append", default=[], metavar="KEY=LO:HI", help="a sampled key's interval")
    cmd.add_argument("--seed", type=int, default=0, help="scrambling seed of --samples (default 0)")
    cmd.add_argument("--set", action="append", default=[], metavar="KEY.PATH=VALUE", help="applies to every point")
    cmd.add_argument("--duration", type=float, help="seconds of controller time per run (= --set loop.duration=S)")
    cmd.add_argument("--metrics", help="comma-separated metric columns in order (glob patterns, e.g. 'min_distance.*')")
    cmd.add_argument("--sort", metavar="COLUMN", help="sort the printed table by this metric or parameter")
    cmd.add_argument("--descending", action="store_true", help="largest first")
    cmd.add_argument("--out", metavar="DIR", help="results folder (default sweeps/<config file name>)")
    cmd.add_argument("--workers", type=int, help="local worker processes (default: one per core)")
    cmd.add_argument("--scheduler", metavar="ADDRESS", help="an existing Dask scheduler, tcp://HOST:PORT")
    cmd.add_argument("--record", choices=["none", "failed", "all"], default="none",
                     help="MCAP logs into DIR/logs/: none (default), runs that did not end ok, all")
    cmd.add_argument("--quiet", action="store_true", help="no progress bar")
    cmd.set_defaults(func=cmd_sweep)

    plot_parser = _Parser(prog="ncic sweep plot", description="Draw a sweep's metric against a parameter (PNG).")
    plot_parser.add_argument("dir", help="a sweep's results folder (with results.json)")
    plot_parser.add_argument("--x", required=True, metavar="KEY", help="the parameter on the x axis")
    plot_parser.add_argument("--y", required=True, metavar="METRIC", help="the metric on the y axis")
    plot_parser.add_argument("--hue", metavar="KEY", help="one curve per value of this parameter")
    plot_parser.add_argument("--logy", action="store_true", help="logarithmic y axis")
    plot_parser.add_argument("--out", metavar="FILE.png", help="default DIR/<METRIC>_vs_<KEY>.png")
    plot_parser.set_defaults(func=cmd_plot)

    # `ncic sweep plot DIR ...` shares the `sweep` word with `ncic sweep CONFIG ...`: route it
    run_parse = cmd.parse_known_args

    def parse_known_args(args=None, namespace=None):
        if args and args[0] == "plot":
            return plot_parser.parse_known_args(args[1:], namespace)
        return run_parse(args, namespace)

    cmd.parse_known_args = parse_known_args


def _split(text: str | None) -> list[str] | None:
    return [s.strip() for s in text.split(",") if s.strip()] if text else None


def cmd_sweep(args) -> int:
    from ncic.config import parse
    from ncic.sweep.engine import Progress, open_client, run_tasks
    from ncic.sweep.points import build_points
    from ncic.sweep.results import RunStore, format_table, select_metrics, sort_rows, table_rows, write_results
    from ncic.sweep.task import FINISHED, metric_names, run_point

    if args.workers is not None and args.workers < 1:
        raise ConfigError("--workers: must be >= 1")
    points = build_points(args.config, args.grid, zip_=args.zip, samples=args.samples, ranges=args.range,
                          sets=args.set, duration=args.duration, seed=args.seed)
    params = list(dict.fromkeys(k for p in points for k in p.params))
    spheres = [s.name for s in parse(points[0].raw).controller.spheres]
    metrics = select_metrics(metric_names(spheres), _split(args.metrics))
    if args.sort and args.sort not in params and args.sort not in metric_names(spheres) + ["status"]:
        raise ConfigError(f"--sort {args.sort}: not a parameter or metric of this sweep")
    out = Path(args.out or Path("sweeps") / Path(args.config).stem)
    store = RunStore(out)
    rows = {p.key: r for p in points if (r := store.load(p.key)) is not None}
    todo = [p for p in points if p.key not in rows]
    reporter.err(f"ncic sweep: {len(points)} runs of {args.config} ({len(rows)} already in {out}, {len(todo)} to run)")
    interrupted = False
    t0 = time.monotonic()
    if todo:
        progress = Progress(len(points), resumed=len(rows), enabled=not args.quiet)
        jobs = [(f"ncic-run-{p.key}-{args.record}", (p, args.record)) for p in todo]
        by_job = {job: p for (job, _), p in zip(jobs, todo)}
        try:
            with open_client(args.workers, args.scheduler) as client:
                where = args.scheduler or f"LocalCluster, {len(client.scheduler_info()['workers'])} workers"
                reporter.err(f"ncic sweep: on {where}")
                for job, row, err in run_tasks(client, run_point, jobs, progress=progress,
                                               ok=lambda r: r.get("status") == "ok", cancellable=True):
                    p = by_job[job]
                    if err is not None:
                        row = {"run": p.key, "status": "error", "error": f"{type(err).__name__}: {err}"}
                    store.save(row)
                    rows[p.key] = row
        except KeyboardInterrupt:
            interrupted = True
            reporter.err("\nncic sweep: interrupted — unfinished runs cancelled; finished runs kept (re-run to resume)")
    table = table_rows(points, rows)
    for p, r in zip(points, table):
        r["command"] = p.command()
    meta = {"config": str(args.config), "grid": args.grid, "zip": args.zip, "samples": args.samples,
            "range": args.range, "seed": args.seed, "set": args.set, "duration": args.duration}
    csv_path, _ = write_results(out, table, params, metrics, meta)
    shown = sort_rows(table, args.sort, args.descending)
    cols = ["run", *params, *[m for m in metrics if m != "fault"], "status"]
    for line in format_table(shown, cols):
        reporter.out(line)
    counts = {s: sum(r["status"] == s for r in table) for s in ("ok", "fault", "unstable", "error", "pending")}
    reporter.out(f"# {len(table)} runs: " + ", ".join(f"{n} {s}" for s, n in counts.items() if n) +
                 f"; {len(points) - len(todo)} resumed; {time.monotonic() - t0:.1f} s; results in {csv_path} and "
                 f"{out / 'results.json'}")
    plot = _default_plot(out, params, metrics, args.sort)
    if plot is not None:
        reporter.out(f"# plot {plot}  (others: ncic sweep plot {out} --x KEY --y METRIC [--hue KEY])")
    for r in table:
        if r["status"] not in ("ok", "pending"):
            why = r.get("fault") or r.get("error") or ""
            reporter.out(f"#   {r['run']} {r['status']}: {why}")
    if interrupted:
        return 130
    return 0 if all(r["status"] in FINISHED for r in table) else 1


def _default_plot(out: Path, params: list[str], metrics: list[str], sort: str | None) -> Path | None:
    """The sorted-by metric (else the first one) against the first parameter, one curve per
    value of the second; None when there is nothing numeric to draw."""
    from ncic.sweep.plot import plot_sweep

    metric_names = [m for m in metrics if m != "fault"]
    y = sort if sort in metric_names else (metric_names[0] if metric_names else None)
    if not params or y is None:
        return None
    try:
        return plot_sweep(out, params[0], y, hue=params[1] if len(params) > 1 else None)
    except ConfigError:  # e.g. list-valued parameters, or no run finished
        return None


def cmd_plot(args) -> int:
    from ncic.sweep.plot import plot_sweep

    path = plot_sweep(args.dir, args.x, args.y, hue=args.hue, out=args.out, logy=args.logy)
    reporter.out(f"ncic sweep plot: {path}")
    return 0
