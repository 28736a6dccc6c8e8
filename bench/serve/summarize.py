"""Summarises several `run.sh` outputs (JSON lines under '# section' headers): median and range per cell.

Usage: python summarize.py run1.txt run2.txt ... -> markdown table on stdout.
"""

import json
import statistics
import sys
from collections import OrderedDict

cells = OrderedDict()
for path in sys.argv[1:]:
    section = None
    for line in open(path):
        line = line.strip()
        if line.startswith("#"):
            section = line[1:].strip()
        elif line.startswith("{"):
            r = json.loads(line)
            if "codec" in r:
                key = (section, r["codec"], "")
                vals = {"p50_us": r["p50_us"]}
            else:
                client = r.get("client", "rust loadgen")
                key = (section, client, r["clients"] if "clients" in r else 1)
                vals = {k: r[k] for k in ("p50_ms", "p99_ms", "throughput_rps") if k in r}
            cells.setdefault(key, []).append(vals)


def fmt(xs):
    if not xs:
        return ""
    m = statistics.median(xs)
    return f"{m:.3g} ({min(xs):.3g}–{max(xs):.3g})" if len(xs) > 1 else f"{m:.3g}"


print(f"Median (min–max) over {len(sys.argv) - 1} rounds.\n")
print("| server | client | clients | p50 | p99 | throughput (req/s) |")
print("|---|---|---|---|---|---|")
for (section, client, n), runs in cells.items():
    if "p50_us" in runs[0]:
        print(f"| {section} | {client} | – | {fmt([r['p50_us'] for r in runs])} µs | | |")
        continue
    p50 = fmt([r["p50_ms"] for r in runs])
    p99 = fmt([r["p99_ms"] for r in runs])
    thr = fmt([r["throughput_rps"] for r in runs if "throughput_rps" in r])
    print(f"| {section} | {client} | {n} | {p50} ms | {p99} ms | {thr} |")
