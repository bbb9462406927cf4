"""The README's two performance tables, from the JSON of a benchmark run.

``python -m benchmarks --json bench.json`` (``--no-fleet`` is enough), then
``python -m benchmarks.readme bench.json``: prints the table of rates and the table of
ratios timed in alternation, in the README's wording, so that the numbers quoted there are
those of one run of the suite.
"""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

from benchmarks.run import paired_ratio

#: The README's names for the channels and sizes in the suite's row labels.
_NAMES = (
    ("N=1e+05", "N = 1e5"), ("N=1e+06", "N = 1e6"), ("N=20", "N = 20"),
    (", R=1, T=300", ""), (", R=1, T=100", ""),
    ("Bernoulli(loss=0.1)", "Bernoulli loss 0.1"),
    ("GilbertElliott(good_to_bad=0.05, bad_to_good=0.3, loss_good=0.0, loss_bad=1.0)",
     "Gilbert-Elliott (0.05, 0.3)"),
    ("(c) N = 1e6, shared A,", "(c) N = 1e6, R = 1, T = 100,"),
    ("false_alarm_rate 1e-05", "false_alarm_rate = 1e-5"),
)
_TWINS = {"channel": "the same without the channel",
          "detection": "the same without the detectors"}


def label(workload: str) -> str:
    """A suite row's label as the README writes it."""
    for old, new in _NAMES:
        workload = workload.replace(old, new)
    return re.sub(r"\(a\) paper-synthetic, N = 20, (\d) policies, R=1000, T=300",
                  r"(a) paper-synthetic, N = 20, R = 1000, T = 300, \1 policies", workload)


def _rate(value: float) -> str:
    return f"{value:.1e}".replace("e+0", "e").replace("e-0", "e-")


def rates_table(rows: list[dict]) -> str:
    """Compiled and numpy rates, the plain loop and the normals floor, per row."""
    lines = ["| workload | compiled | numpy | plain Python loop | compiled / loop | "
             "compiled / normals floor |", "|---|---:|---:|---:|---:|---:|"]
    for row in rows:
        if "compiled" not in row["engines"]:        # a smoke test's row (--quick)
            continue
        compiled = row["engines"]["compiled"]["rate"]
        numpy_rate = row["engines"].get("numpy", {}).get("rate")
        loop = row.get("plain_loop")
        # The plain loop has no detectors: a detecting row would show its twin's.
        loop = loop if loop is not None and row.get("twin_kind") != "detection" else None
        lines.append(f"| {label(row['workload'])} | {_rate(compiled)} | "
                     f"{_rate(numpy_rate) if numpy_rate else 'n/a'} | "
                     f"{_rate(loop) if loop else 'n/a'} | "
                     f"{f'{compiled / loop:.0f}x' if loop else 'n/a'} | "
                     f"{compiled / row['normals_floor']:.2f} |")
    return "\n".join(lines)


def ratios_table(rows: list[dict]) -> str:
    """The compiled rate of each row with a twin over the twin's, timed in alternation."""
    lines = ["| workload (compiled engine) | timed in alternation with | rate ratio |",
             "|---|---|---:|"]
    for row in rows:
        if "compiled" not in row.get("paired", {}):
            continue
        twin = _TWINS.get(row.get("twin_kind"), "round-robin on the same fleet")
        lines.append(f"| {label(row['workload'])} | {twin} | {paired_ratio(row):.2f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Print both tables from the JSON file named on the command line."""
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print("usage: python -m benchmarks.readme BENCH.json", file=sys.stderr)
        return 2
    rows = json.loads(Path(argv[0]).read_text())["rows"]
    print(rates_table(rows) + "\n\n" + ratios_table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
