#!/usr/bin/env python3
"""The main job end to end: time every stage of ``make demo`` in a scratch directory, then the re-run.

    .venv/bin/python benchmarks/bench_main_job.py                          # default settings (target < 15 min)
    .venv/bin/python benchmarks/bench_main_job.py --set LOOP_DAYS=2 --set SYSID_DAYS=30   # a quick check

Runs the repository's Makefile (``make -f <repo>/Makefile``) in a scratch directory (``--workdir``, default a new
temporary one) so the repository's own ``data/``, ``artifacts/`` and ``reports/`` are left alone: one ``make``
call per stage target, in the order ``make demo`` builds them, each timed (wall clock, and CPU of the stage's
processes from ``getrusage``), its output in ``<workdir>/logs/<stage>.log``. Then ``make demo`` once more, which
must skip every stage (the Makefile's promise that re-running skips up-to-date stages). The venv is the
repository's (``VENV=<repo>/.venv``, its install stamp treated as up to date: nothing is installed). Prints a
table and the total against the 15-minute target, and writes ``--out`` as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
TARGET_S = 15 * 60.0

STAGES: tuple[tuple[str, str], ...] = (
    ("generate data", "data/sysid.csv"),
    ("identify SSM", "artifacts/ssm/metrics.json"),
    ("train + export policy", "artifacts/policy.onnx"),
    ("DPC loop (service over HTTP)", "reports/dpc/kpis.json"),
    ("RBC loop", "reports/rbc/kpis.json"),
    ("MPC loop (oracle)", "reports/mpc/kpis.json"),
    ("compare", "reports/comparison.txt"),
)
"""(stage, file target of the Makefile), in the order ``make demo`` builds them."""


def children_cpu_s() -> float:
    """CPU time (user + system) of every finished child process so far, s."""
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def make(workdir: Path, target: str, settings: list[str], log: Path) -> tuple[int, float, float]:
    """``make <target>`` in ``workdir``; returns (exit code, wall s, CPU s)."""
    venv = REPO / ".venv"
    command = ["make", "-f", str(REPO / "Makefile"), f"VENV={venv}", "-o", str(venv / ".installed-stamp"),
               *settings, target]
    # the repository first on the path: from another directory, an editable install made before a package had its
    # __init__.py resolves it as a namespace package (its __init__ never runs)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")]))}
    cpu0, wall0 = children_cpu_s(), time.perf_counter()
    with log.open("w") as out:
        code = subprocess.call(command, cwd=workdir, stdout=out, stderr=subprocess.STDOUT, env=env)
    return code, time.perf_counter() - wall0, children_cpu_s() - cpu0


def prepare(workdir: Path) -> None:
    """The scratch directory: links to what the Makefile's recipes read from the repository."""
    workdir.mkdir(parents=True, exist_ok=True)
    (workdir / "logs").mkdir(exist_ok=True)
    for name in ("pyproject.toml", "scripts"):
        link = workdir / name
        if not link.exists():
            link.symlink_to(REPO / name)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--workdir", type=Path, default=None, help="scratch directory (default: a new temp dir)")
    parser.add_argument("--set", action="append", default=[], metavar="VAR=VALUE",
                        help="Makefile variable, e.g. LOOP_DAYS=2 (repeatable; default: the Makefile's defaults)")
    parser.add_argument("--out", type=Path, default=Path("reports/bench_main_job.json"), help="JSON result file")
    args = parser.parse_args(argv)
    bad = [item for item in args.set if "=" not in item]
    if bad:
        parser.error(f"--set expects VAR=VALUE, got {bad}")
    workdir = args.workdir or Path(tempfile.mkdtemp(prefix="dpc-main-job-"))
    prepare(workdir)
    load_start = os.getloadavg()[0]
    print(f"# machine: {os.cpu_count()} cores, {platform.machine()}, Python {platform.python_version()}, load "
          f"average {load_start:.1f} at start; workdir {workdir}; settings {args.set or 'Makefile defaults'}",
          flush=True)
    rows: list[dict[str, Any]] = []
    failed = False
    for stage, target in STAGES:
        name = target.replace("/", "_")
        code, wall, cpu = make(workdir, target, args.set, workdir / "logs" / f"{name}.log")
        rows.append({"stage": stage, "target": target, "exit_code": code, "wall_s": wall, "cpu_s": cpu})
        print(f"{stage:<30} {wall:>8.1f} s wall {cpu:>8.1f} s CPU  {'ok' if code == 0 else f'FAILED ({code})'}",
              flush=True)
        if code != 0:
            failed = True
            print(f"  see {workdir / 'logs' / f'{name}.log'}", flush=True)
            break
    rerun = None
    if not failed:
        code, wall, cpu = make(workdir, "demo", args.set, workdir / "logs" / "rerun.log")
        rebuilt = [line for line in (workdir / "logs" / "rerun.log").read_text().splitlines()
                   if line.startswith(str(REPO / ".venv"))]
        rerun = {"exit_code": code, "wall_s": wall, "stages_rerun": len(rebuilt)}
        print(f"{'re-run of make demo':<30} {wall:>8.1f} s wall  {len(rebuilt)} stage command(s) re-run "
              f"(expected 0)", flush=True)
    total = sum(r["wall_s"] for r in rows)
    print(f"{'total':<30} {total:>8.1f} s wall ({total / 60:.1f} min; target {TARGET_S / 60:.0f} min: "
          f"{'met' if total <= TARGET_S and not failed else 'NOT met'}); load average {os.getloadavg()[0]:.1f} "
          "at the end", flush=True)
    payload = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "cpu_count": os.cpu_count(),
               "python": platform.python_version(), "load_avg_start": load_start,
               "load_avg_end": os.getloadavg()[0], "settings": args.set, "workdir": str(workdir), "stages": rows,
               "total_wall_s": total, "target_s": TARGET_S, "rerun": rerun}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(payload, indent=2) + "\n", encoding="utf-8")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
