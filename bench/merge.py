#!/usr/bin/env python3
"""Rebuild BENCHMARKS.md from bench/results/*.md (each file one section, headings shifted one level down).

The text of BENCHMARKS.md before its first '## ' heading (machine, date, caveats) is kept as written.
    python3 bench/merge.py
"""

import re
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
ORDER = ["policy", "inference", "train", "vision", "lm", "loaders", "img_focus", "data", "serve", "dist", "sim"]


def main():
    out = REPO / "BENCHMARKS.md"
    head = re.split(r"(?m)^## ", out.read_text(), maxsplit=1)[0].rstrip() + "\n"
    res = REPO / "bench" / "results"
    names = [n for n in ORDER if (res / f"{n}.md").exists()]
    names += sorted(p.stem for p in res.glob("*.md") if p.stem not in ORDER)
    head = re.sub(r"(?ms)^Contents:.*?(?=\n\n|\Z)", "", head).rstrip() + "\n"
    parts = [head, "\nContents: " + " · ".join(f"[{n}](bench/results/{n}.md)" for n in names) + "\n"]
    for n in names:
        text = (res / f"{n}.md").read_text().rstrip()
        text = re.sub(r"(?m)^(#+) ", lambda m: "#" + m.group(1) + " ", text)
        title, _, body = text.partition("\n")
        parts.append(f"\n{title}\n\nSource: [`bench/results/{n}.md`](bench/results/{n}.md)\n{body}\n")
    out.write_text("".join(parts))
    print(f"BENCHMARKS.md: {len(names)} sections ({', '.join(names)})")


if __name__ == "__main__":
    main()
