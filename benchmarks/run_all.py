"""Run every benchmark script in ``benchmarks/`` (``make bench``); each writes its own JSON.

Each ``benchmarks/<name>.py`` (other than this file and ``__init__``) runs in its own
process (``python -m benchmarks.<name>``), one after another, so they do not compete for
the cores. ``--quick`` passes each script its quick settings: ``--quick`` where the script
accepts it, otherwise the arguments in ``QUICK_ARGS``. A summary (exit codes, seconds)
goes to ``benchmarks/results/run_all.json``.

Usage: ``python -m benchmarks.run_all [--quick] [--only a,b] [--timeout S]``.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

from reachjax.util.files import atomic_write_json

HERE = Path(__file__).resolve().parent
#: long acceptance runs (about 45 minutes on 2 cores) and the GPU run (``make gpu-run``), run on their own
SKIP = {"__init__", "run_all", "training_quality", "gpu_run"}
#: quick settings of scripts that have no ``--quick`` flag.
QUICK_ARGS = {"training_throughput": ["--repeats", "1", "--workloads", "3x128@4000"],
              "fidelity": ["--n", "64"],
              "whole_tube": ["--n", "300", "--epsilon", "0.1", "--beta", "0.05", "--volume-samples", "8192",
                             "--resolution", "21", "21", "16", "--check", "2000"],
              "tube_horizons": ["--n", "128", "--lowest", "90", "--slots", "64"]}


def discover() -> list[str]:
    return sorted(p.stem for p in HERE.glob("*.py") if p.stem not in SKIP and not p.stem.startswith("_"))


def quick_args(name: str) -> list[str]:
    if name in QUICK_ARGS:
        return list(QUICK_ARGS[name])
    return ["--quick"] if "--quick" in (HERE / f"{name}.py").read_text() else []


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="small settings (a smoke run)")
    parser.add_argument("--only", default=None, help="comma-separated benchmark names")
    parser.add_argument("--timeout", type=float, default=1800, help="seconds per benchmark")
    parser.add_argument("--results", type=Path, default=HERE / "results", help="JSON directory")
    args = parser.parse_args(argv)
    names = discover()
    if args.only:
        wanted = args.only.split(",")
        unknown = sorted(set(wanted) - set(names))
        if unknown:
            parser.error(f"unknown benchmarks {unknown}; available: {names}")
        names = [n for n in names if n in wanted]
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(HERE.parent), env.get("PYTHONPATH")]))
    summary = {}
    for name in names:
        cmd = [sys.executable, "-m", f"benchmarks.{name}", "--out", str(args.results / f"{name}.json")]
        cmd += quick_args(name) if args.quick else []
        print(f"== {name}: {' '.join(cmd[1:])}", flush=True)
        t0 = time.time()
        try:
            rc = subprocess.run(cmd, cwd=HERE.parent, env=env, timeout=args.timeout).returncode
        except subprocess.TimeoutExpired:
            rc = "timeout"
        summary[name] = {"returncode": rc, "seconds": round(time.time() - t0, 1),
                         "json": str(args.results / f"{name}.json")}
        print(f"== {name}: {'ok' if rc == 0 else f'FAILED ({rc})'} in {summary[name]['seconds']} s", flush=True)
    atomic_write_json(args.results / "run_all.json", {"quick": args.quick, "benchmarks": summary})
    failed = [n for n, s in summary.items() if s["returncode"] != 0]
    if failed:
        print(f"failed: {failed}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
