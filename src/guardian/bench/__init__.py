"""`guardian bench`: the benchmark suite, one module per table, shared by the command and `benchmarks/`.

Everything is measured in one run on one machine and written to DIR/bench.json, DIR/*.png and a
Markdown table DIR/performance.md. Nothing here is asserted by the tests; the numbers are what the
machine that ran it measured.
"""

from guardian.bench.suite import run

__all__ = ["run"]
