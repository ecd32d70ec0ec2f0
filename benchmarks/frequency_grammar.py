"""Cost of parsing frequency specifications, hostile ones against the paper's sweep.

Prints, for each specification, the time per parse and the peak memory of one
parse, and each as a ratio to the paper's ``1:77`` in the same run.  Before the
grammar was bounded, ``30000000`` took 1.26 GB and ``1:20000,1:20000`` 19 s.

    python benchmarks/frequency_grammar.py
"""

from __future__ import annotations

import time
import tracemalloc

from mpitof.config import parse_frequencies
from mpitof.errors import ConfigError

SPECS = {
    "paper 1:77": "1:77",
    "list 1,2,5,9": "1,2,5,9",
    "count 30000000": "30000000",
    "overlap 1:20000,1:20000": "1:20000,1:20000",
    "huge 1:10^26": "1:" + "9" * 26,
    "5000 digits": "9" * 5000,
    "2000-char list": ",".join(["77"] * 666),
}


def measure(spec: str, top: int | None) -> tuple[float, int, str]:
    def once() -> str:
        try:
            return f"{len(parse_frequencies(spec, max_index=top))} indices"
        except ConfigError as exc:
            return "refused: " + str(exc).split(":", 2)[1].strip()[:40]

    outcome = once()
    runs = 0
    start = time.perf_counter()
    while time.perf_counter() - start < 0.2:
        once()
        runs += 1
    per_call = (time.perf_counter() - start) / runs
    tracemalloc.start()
    once()
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    return per_call, peak, outcome


def main() -> None:
    for top in (77, None):
        print(f"\nmax_index={top}")
        rows = {name: measure(spec, top) for name, spec in SPECS.items()}
        base_t, base_m, _ = rows["paper 1:77"]
        print(f"{'spec':26} {'time/parse':>12} {'x 1:77':>8} {'peak mem':>10} {'x 1:77':>8}  outcome")
        for name, (t, m, outcome) in rows.items():
            print(f"{name:26} {t * 1e6:10.1f} us {t / base_t:8.2f} {m / 1024:8.1f} KiB {m / base_m:8.2f}  {outcome}")


if __name__ == "__main__":
    main()
