#!/usr/bin/env python3
"""Run the project's benchmarks, print a table, optionally write JSON.

    python benchmarks/run.py [--quick] [NAME ...] [--json FILE]

Every ``benchmarks/bench_*.py`` module defines ``run(quick: bool) -> dict`` returning
``{figure_name: {"value": number, "unit": str, "note": str}}`` (``"aim"`` optional). NAME selects
modules (``aam``) or single figures (``aam_render_fps``); a module runs when it or one of its
figures is named. The JSON file is ``{"figures": {...}, "machine": {...}}``.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import platform
import sys
import time
import traceback
from pathlib import Path

HERE = Path(__file__).resolve().parent


def machine():
    info = {"python": platform.python_version(), "platform": platform.platform(),
            "cpus": os.cpu_count(), "processor": platform.processor() or platform.machine()}
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                info["cpu"] = line.split(":", 1)[1].strip()
                break
        with open("/proc/meminfo") as f:
            info["mem_gib"] = round(int(f.readline().split()[1]) / 2**20, 1)
    except OSError:
        pass
    return info


def modules():
    for path in sorted(HERE.glob("bench_*.py")):
        spec = importlib.util.spec_from_file_location(path.stem, path)
        yield path.stem[len("bench_"):], spec


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("names", nargs="*", help="modules or figures to run (default: all)")
    ap.add_argument("--quick", action="store_true", help="smaller inputs, for a fast look")
    ap.add_argument("--json", metavar="FILE", help="write the figures as JSON")
    args = ap.parse_args(argv)
    sys.path.insert(0, str(HERE))
    wanted = set(args.names)
    figures, failed = {}, []
    for name, spec in modules():
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        declared = set(getattr(module, "FIGURES", ()))
        if wanted and name not in wanted and not (declared & wanted):
            continue
        t0 = time.perf_counter()
        print(f"[{name}] running ...", file=sys.stderr, flush=True)
        try:
            got = module.run(quick=args.quick)
        except Exception:
            traceback.print_exc()
            failed.append(name)
            continue
        if wanted and name not in wanted:
            got = {k: v for k, v in got.items() if k in wanted}
        figures.update(got)
        print(f"[{name}] {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)
    width = max([len(k) for k in figures] + [6])
    print(f"{'figure':<{width}}  {'value':>12}  {'unit':<10}  note")
    for k, v in figures.items():
        val = v["value"]
        val = f"{val:.4g}" if isinstance(val, (int, float)) else str(val)
        aim = f" (aim {v['aim']})" if v.get("aim") else ""
        print(f"{k:<{width}}  {val:>12}  {v.get('unit', ''):<10}  {v.get('note', '')}{aim}")
    if args.json:
        tmp = Path(args.json).with_suffix(".tmp")
        tmp.write_text(json.dumps({"figures": figures, "machine": machine()}, indent=2))
        os.replace(tmp, args.json)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
