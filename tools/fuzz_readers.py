"""Fuzz every reader and sidecar for longer than the suite does, and report
how many cases ran and how each ended.

    python tools/fuzz_readers.py --cases 2000            # per reader
    python tools/fuzz_readers.py --cases 500 --reader ply-binary --seed 7

The seeds, mutations and pass criterion are the suite's own
(``tests/fuzz_cases.py``): a case passes when the reader returns (the mutation
left a valid file) or raises ``InputError`` within the time and allocation
bounds. Exit status 1 if any case failed (the first failures are printed).
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from collections import Counter

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, "..", "tests"))

from hypothesis import HealthCheck, given, settings  # noqa: E402

import fuzz_cases as F  # noqa: E402


def _case(reader, seeds: str, cases: int, tally: Counter, failures: list):
    """The hypothesis test of one reader, counting outcomes into ``tally``."""
    @settings(max_examples=cases, deadline=None, database=None,
              suppress_health_check=list(HealthCheck), derandomize=False)
    @given(content=F.mutation(reader, seeds))
    def case(content):
        try:
            tally[F.run_case(reader, seeds, content)] += 1
        except F.CaseFailed as e:
            tally["failed"] += 1
            if len(failures) < 5:
                failures.append(f"{e} (content {content[:80]!r}...)")

    return case


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", type=int, default=1000, help="cases per reader")
    ap.add_argument("--reader", action="append", help="only these readers (repeatable)")
    ap.add_argument("--seed", type=int, default=None, help="random seed (default: random)")
    ap.add_argument("--data", default=None,
                    help="the real data folder (default: as the tests find it)")
    args = ap.parse_args()
    if args.data is None:
        from conftest import DATA

        args.data = DATA
    readers = [r for r in F.READERS if not args.reader or r.name in args.reader]
    seeds = tempfile.mkdtemp(prefix="mrviz-fuzz-seeds-")
    F.make_seeds(args.data, seeds)
    total_failed = 0
    print(f"{'reader':<14} {'cases':>7} {'read':>7} {'InputError':>10} {'failed':>7} {'s':>7}")
    for reader in readers:
        tally: Counter = Counter()
        failures: list[str] = []
        case = _case(reader, seeds, args.cases, tally, failures)
        if args.seed is not None:
            from hypothesis import seed

            case = seed(args.seed)(case)
        t0 = time.perf_counter()
        case()
        n = sum(tally.values())
        print(f"{reader.name:<14} {n:>7} {tally['read']:>7} {tally['InputError']:>10} "
              f"{tally['failed']:>7} {time.perf_counter() - t0:>7.1f}", flush=True)
        for f in failures:
            print(f"    FAILED: {f}")
        total_failed += tally["failed"]
    return 1 if total_failed else 0


if __name__ == "__main__":
    sys.exit(main())
