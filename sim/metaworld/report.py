"""A self-contained evaluation report page (issue 16): `report.html` beside `results.md`.

One HTML file that opens from disk with no server: the success tables (the same markdown tables eval.py and
bench_sim.py write, rendered), the bar chart (a PNG embedded as a data URI), the condition-space diagnostics where
the comparison has them, and the rollout videos inline (`<video>` with the mp4 embedded), one row per video,
failures first. Nothing is fetched from the network; the file can be mailed or committed as it is.

    python sim/metaworld/report.py RESULTS_DIR    # (re)writes RESULTS_DIR/report.html from eval.py's results.json
"""

from __future__ import annotations

import base64
import html
import json
import re
import sys
from pathlib import Path

CSS = """
body { font-family: DejaVu Sans, Helvetica, Arial, sans-serif; margin: 2em auto; max-width: 1200px; color: #222; }
h1 { font-size: 1.5em; } h2 { font-size: 1.2em; margin-top: 1.6em; border-bottom: 1px solid #ccc; }
table { border-collapse: collapse; margin: 0.8em 0; font-size: 0.9em; }
th, td { border: 1px solid #bbb; padding: 3px 7px; text-align: right; }
th { background: #f0f0f0; } td:first-child, th:first-child { text-align: left; }
p { line-height: 1.4; } img.chart { max-width: 100%; border: 1px solid #ddd; }
.videos { display: flex; flex-wrap: wrap; gap: 14px; }
.video { border: 1px solid #ccc; padding: 6px; width: 270px; font-size: 0.85em; }
.video video { width: 256px; height: 256px; image-rendering: pixelated; background: #000; }
.fail { color: #b00; font-weight: bold; } .ok { color: #080; font-weight: bold; }
"""


def _inline(text: str) -> str:
    """Markdown inline subset: escaping, **bold**, `code`, [text](link)."""
    t = html.escape(text, quote=False)
    t = re.sub(r"\*\*(.+?)\*\*", r"<b>\1</b>", t)
    t = re.sub(r"`(.+?)`", r"<code>\1</code>", t)
    return re.sub(r"\[(.+?)\]\((.+?)\)", r'<a href="\2">\1</a>', t)


def markdown_to_html(md: str) -> str:
    """The subset of markdown the result tables use: `#` headings, pipe tables, paragraphs."""
    out, table = [], []

    def flush() -> None:
        if not table:
            return
        rows = [[c.strip() for c in r.strip().strip("|").split("|")] for r in table]
        body = [r for r in rows[1:] if not all(re.fullmatch(r":?-+:?", c) for c in r)]
        out.append("<table><tr>" + "".join(f"<th>{_inline(c)}</th>" for c in rows[0]) + "</tr>")
        out.extend("<tr>" + "".join(f"<td>{_inline(c)}</td>" for c in r) + "</tr>" for r in body)
        out.append("</table>")
        table.clear()

    for line in md.splitlines():
        if line.lstrip().startswith("|"):
            table.append(line)
            continue
        flush()
        if not line.strip():
            continue
        m = re.match(r"(#+)\s+(.*)", line)
        if m:
            level = min(len(m.group(1)) + 1, 4)  # the page's own title is the only <h1>
            out.append(f"<h{level}>{_inline(m.group(2))}</h{level}>")
        else:
            out.append(f"<p>{_inline(line)}</p>")
    flush()
    return "\n".join(out)


def data_uri(path: Path, mime: str) -> str:
    return f"data:{mime};base64," + base64.b64encode(path.read_bytes()).decode()


def chart_html(png: Path | None, alt: str) -> str:
    if png is None or not png.is_file():
        return "<p>(no chart: matplotlib missing when the results were written)</p>"
    return f'<img class="chart" alt="{html.escape(alt)}" src="{data_uri(png, "image/png")}">'


def videos_html(videos: list[dict]) -> str:
    """videos: {label, task, condition, success, path}; failures first, then by task and condition."""
    if not videos:
        return "<p>(no videos recorded: eval.py --videos 0)</p>"
    cells = []
    for v in sorted(videos, key=lambda v: (v["success"], v["task"], v["condition"], v["label"])):
        path = Path(v["path"])
        if not path.is_file():
            continue
        verdict = '<span class="ok">success</span>' if v["success"] else '<span class="fail">failure</span>'
        cells.append(
            f'<div class="video" data-task="{html.escape(v["task"])}" data-success="{str(v["success"]).lower()}">'
            f'<video controls muted loop playsinline preload="auto" src="{data_uri(path, "video/mp4")}"></video>'
            f"<br>{verdict} · {html.escape(v['task'])} · {html.escape(v['condition'])}<br>{html.escape(v['label'])}"
            "</div>")
    return '<div class="videos">\n' + "\n".join(cells) + "\n</div>"


def page(title: str, sections: list[tuple[str, str]]) -> str:
    body = "\n".join(f"<h2>{html.escape(h)}</h2>\n{content}" for h, content in sections)
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>'
            f"<style>{CSS}</style></head>\n<body>\n<h1>{html.escape(title)}</h1>\n{body}\n</body></html>\n")


def eval_videos(results: dict, eval_dir: Path, label: str) -> list[dict]:
    """The videos one eval.py run recorded, with their outcome (from the file name eval.py gives them)."""
    out = []
    for cond, c in results.get("conditions", {}).items():
        for task, t in c["tasks"].items():
            for rel in t.get("videos", []):
                out.append({"label": label, "task": task, "condition": cond, "success": rel.endswith("_ok.mp4"),
                            "path": eval_dir / rel})
    return out


def eval_chart(results: dict, path: Path) -> Path | None:
    """Per-task success with its 95 % Wilson interval, one bar group per task, a bar per condition."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        import numpy as np
    except ImportError:
        return None
    conds = list(results["conditions"])
    tasks = list(next(iter(results["conditions"].values()))["tasks"]) if conds else []
    if not tasks:
        return None
    x = np.arange(len(tasks))
    w = 0.8 / len(conds)
    fig, ax = plt.subplots(figsize=(max(6, 1.0 * len(tasks) + 2), 3.6))
    for i, c in enumerate(conds):
        ts = results["conditions"][c]["tasks"]
        r = np.array([100 * ts[t]["rate"] for t in tasks])
        lo = np.array([100 * ts[t]["ci95"][0] for t in tasks])
        hi = np.array([100 * ts[t]["ci95"][1] for t in tasks])
        ax.bar(x + (i - (len(conds) - 1) / 2) * w, r, w, yerr=[r - lo, hi - r], capsize=3, label=c)
    ax.set_xticks(x, [t.removesuffix("-v3") for t in tasks], rotation=30, ha="right")
    ax.set_ylim(0, 105)
    ax.set_ylabel("success (%)")
    ax.set_xlabel("task")
    ax.set_title(f"{results['policy']}: closed-loop success per task, 95% Wilson interval")
    ax.legend(title="condition", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def write_eval_report(eval_dir: Path) -> Path:
    """eval.py's results.json and results.md in `eval_dir` -> `eval_dir/report.html` (and `results.png`)."""
    results = json.loads((eval_dir / "results.json").read_text())
    md = (eval_dir / "results.md").read_text()
    chart = eval_chart(results, eval_dir / "results.png")
    title = f"Meta-World closed-loop evaluation: {results['policy']}"
    sections = [("Success", markdown_to_html(md.split("\n", 1)[1] if md.startswith("# ") else md)),
                ("Chart", chart_html(chart, "success per task")),
                ("Rollouts (failures first)", videos_html(eval_videos(results, eval_dir, results["policy"])))]
    out = eval_dir / "report.html"
    out.write_text(page(title, sections))
    return out


def write_comparison_report(out: Path, md: str, eval_dirs: dict[str, Path]) -> Path:
    """bench_sim's results.md (success tables, intervals, paired differences, held-out diagnostics), its
    results.png, and every evaluation's videos (`eval_dirs`: label -> eval.py output folder)."""
    videos = []
    for label, d in eval_dirs.items():
        if (d / "results.json").is_file():
            videos += eval_videos(json.loads((d / "results.json").read_text()), d, label)
    sections = [("Results", markdown_to_html(md)),
                ("Chart", chart_html(out / "results.png", "success per task and policy")),
                ("Rollouts (failures first)", videos_html(videos))]
    path = out / "report.html"
    path.write_text(page("Meta-World comparison: vanilla VLA vs WoG vs w/o cotrain", sections))
    return path


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    print(write_eval_report(Path(sys.argv[1])))
