"""Where the test suite's CPU goes: the summary of ``pytest --cpu-profile``.

    .venv/bin/python -m pytest -n 2 --dist loadfile -m "not wallclock" \\
        --cpu-profile out/cpu/parallel
    .venv/bin/python benchmarks/suite_cpu.py out/cpu/parallel

Each test's CPU is its own process's (the pytest worker) plus that of the
child processes it started and reaped (node processes, command lines, a
process pool); a module-scoped fixture counts in the first test that used
it, a child reaped later in the test that reaped it.
"""

from __future__ import annotations

import argparse
import collections
import glob
import json
import re
import sys


def load(prefixes):
    rows = []
    for prefix in prefixes:
        for path in sorted(glob.glob(f"{prefix}.*.jsonl")):
            with open(path) as fh:
                rows += [json.loads(line) for line in fh if line.strip()]
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("prefix", nargs="+",
                    help="the PREFIX given to --cpu-profile")
    ap.add_argument("--top", type=int, default=25,
                    help="the most expensive tests to list (default 25)")
    args = ap.parse_args(argv)
    rows = load(args.prefix)
    if not rows:
        print(f"no {args.prefix[0]}.*.jsonl", file=sys.stderr)
        return 1
    cpu = lambda r: r["self_s"] + r["children_s"]  # noqa: E731
    total = sum(map(cpu, rows))
    print(f"{len(rows)} tests: {total:.1f} s of CPU "
          f"({sum(r['self_s'] for r in rows):.1f} s in pytest, "
          f"{sum(r['children_s'] for r in rows):.1f} s in child processes), "
          f"{sum(r['wall_s'] for r in rows):.1f} s of test wall time")
    if any("gc_s" in r for r in rows):
        print(f"the garbage collector in pytest: "
              f"{sum(r.get('gc_s', 0.0) for r in rows):.1f} s of it")
    by_module = collections.Counter()
    by_test = collections.Counter()
    for r in rows:
        by_module[r["test"].split("::")[0]] += cpu(r)
        by_test[re.sub(r"\[.*\]$", "[...]", r["test"])] += cpu(r)
    print("\nby module:")
    for name, s in by_module.most_common():
        print(f"  {s:7.1f} s  {100 * s / total:4.1f} %  {name}")
    print(f"\nthe {args.top} most expensive tests (parametrizations added "
          "up):")
    for name, s in by_test.most_common(args.top):
        print(f"  {s:7.1f} s  {name}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
