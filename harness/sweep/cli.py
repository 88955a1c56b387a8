"""The ``sweep`` subcommand of ``python -m harness`` (registered in harness/cli.py)."""
from __future__ import annotations

import sys
from pathlib import Path


def add_sweep_parser(sub) -> None:
    p = sub.add_parser("sweep", help="a robustness campaign (TOML file) of many closed loops on Dask")
    p.add_argument("campaign", nargs="?", type=Path, help="campaign file, e.g. examples/mismatch.toml")
    p.add_argument("--out", help="output folder: results.parquet, summary.md, figures/")
    p.add_argument("--workers", type=int, default=None,
                   help="LocalCluster worker processes (default: one per core)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="use a running Dask cluster, e.g. tcp://host:8786")
    p.add_argument("--resume", action="store_true", help="continue in --out: skip the runs already recorded")
    p.add_argument("--retry-failed", action="store_true", help="with --resume: run again the runs that failed")
    p.add_argument("--limit", type=int, default=None, help="only the first N runs of the campaign")
    p.add_argument("--format", choices=("parquet", "csv"), default="parquet", help="results table format")
    p.add_argument("--no-figures", action="store_true", help="summary only")
    p.add_argument("--bench", action="store_true",
                   help="throughput with 1 and 2 workers and memory per worker, printed "
                        "(campaign default examples/bench.toml, --out default out/sweep_bench)")
    p.add_argument("--bench-runs", type=int, default=500, help="runs per configuration for --bench (default 500)")
    p.set_defaults(func=cmd_sweep)


def cmd_sweep(args) -> None:
    """Errors a user can cause are ValueError (CampaignError): harness.cli prints them as one line, exit 2."""
    from harness.sweep.campaign import load_campaign
    from harness.sweep.runner import run_bench, run_campaign
    from harness.sweep.report import summary_text

    if args.workers is not None and args.workers < 1:
        raise ValueError(f"--workers must be at least 1, got {args.workers}")
    if args.bench:
        if args.bench_runs < 1:
            raise ValueError(f"--bench-runs must be at least 1, got {args.bench_runs}")
        campaign = load_campaign(args.campaign or Path("examples") / "bench.toml")
        run_bench(campaign, args.bench_runs, Path(args.out or "out/sweep_bench"),
                  log=lambda line: print(line, flush=True))
        return
    if args.campaign is None or args.out is None:
        raise ValueError("sweep needs a CAMPAIGN file and --out DIR (or --bench)")
    campaign = load_campaign(args.campaign)
    try:
        summary = run_campaign(campaign, Path(args.out), workers=args.workers, scheduler=args.scheduler,
                               resume=args.resume, limit=args.limit, fmt=args.format,
                               retry_failed=args.retry_failed, figures=not args.no_figures,
                               log=lambda line: print(line, file=sys.stderr, flush=True))
    except KeyboardInterrupt as exc:
        if str(exc):
            print(f"sweep: {exc}", file=sys.stderr)
        raise
    print(summary_text(summary), end="")
