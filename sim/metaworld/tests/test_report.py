"""The evaluation report page (issue 16) opened in a real headless browser: Chromium from Debian (set-up installs
it), driven over the DevTools protocol. The page must show the success table, the chart and a video that the
browser can decode (`readyState` >= HAVE_CURRENT_DATA), failures first, with nothing fetched from a server."""

import base64
import io
import json
import os
import shutil
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import eval as mw_eval  # noqa: E402
import report  # noqa: E402
import simlib  # noqa: E402

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def frames(n: int, colour: tuple[int, int, int]) -> list[np.ndarray]:
    """A square moving across a grey frame: a real h264 stream of n frames."""
    out = []
    for i in range(n):
        f = np.full((128, 128, 3), 90, dtype=np.uint8)
        f[40:72, 4 * i % 96:4 * i % 96 + 32] = colour
        out.append(f)
    return out


def fake_eval(tmp: Path) -> Path:
    """An eval.py output folder: results.json / results.md as eval.py writes them, one success and one failure video."""
    d = tmp / "eval"
    tasks = {}
    for task, ok, colour in (("reach-v3", True, (0, 200, 0)), ("push-v3", False, (200, 0, 0))):
        rel = f"videos/none/{task}_ep000_{'ok' if ok else 'fail'}.mp4"
        simlib.write_mp4(d / rel, frames(24, colour))
        k = 2 if ok else 0
        tasks[task] = {"instruction": task, "successes": k, "episodes": 2, "rate": k / 2,
                       "ci95": list(simlib.wilson_interval(k, 2)), "per_episode": [ok, ok], "videos": [rel]}
    results = {"policy": "test-policy", "seed": 1, "episodes_per_task": 2, "expert": False, "execute": 8,
               "conditions": {"none": {"tasks": tasks, "average": 0.5}}}
    (d / "results.json").write_text(json.dumps(results))
    (d / "results.md").write_text(mw_eval.markdown(results, list(tasks), "Meta-World closed-loop success: test"))
    return d


class Page:
    """One Chromium tab over the DevTools protocol (websockets, as openpi-client uses)."""

    def __init__(self, url: str, profile: Path):
        from websockets.sync.client import connect

        self.proc = subprocess.Popen(
            [CHROMIUM, "--headless=new", "--no-sandbox", "--disable-gpu", "--no-first-run", "--mute-audio",
             "--autoplay-policy=no-user-gesture-required", f"--user-data-dir={profile}", "--remote-debugging-port=0",
             "--window-size=1280,1600", url],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        port_file = profile / "DevToolsActivePort"
        deadline = time.monotonic() + 60
        while not port_file.is_file() or not port_file.read_text().strip():
            assert self.proc.poll() is None, "chromium exited before it opened its DevTools port"
            assert time.monotonic() < deadline, "chromium did not open its DevTools port in 60 s"
            time.sleep(0.2)
        port = int(port_file.read_text().split()[0])
        while True:
            tabs = json.load(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list"))
            pages = [t for t in tabs if t.get("type") == "page" and t.get("url", "").startswith("file:")]
            if pages:
                break
            assert time.monotonic() < deadline, f"no tab with the report: {tabs}"
            time.sleep(0.2)
        self.ws = connect(pages[0]["webSocketDebuggerUrl"], max_size=64 << 20)
        self.next_id = 0

    def call(self, method: str, **params) -> dict:
        self.next_id += 1
        self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv(timeout=60))
            if msg.get("id") == self.next_id:
                assert "error" not in msg, msg
                return msg["result"]

    def js(self, expr: str):
        r = self.call("Runtime.evaluate", expression=expr, returnByValue=True)
        assert "exceptionDetails" not in r, r
        return r["result"].get("value")

    def close(self) -> None:
        self.ws.close()
        self.proc.kill()
        self.proc.wait()


@pytest.fixture
def chromium():
    if CHROMIUM is None:
        if os.environ.get("CI"):
            pytest.fail("chromium is not installed (scripts/setup.sh installs Debian's chromium)")
        pytest.skip("chromium is not installed (scripts/setup.sh installs it)")
    return CHROMIUM


def test_report_page_shows_table_chart_and_playable_videos_in_chromium(tmp_path, chromium):
    d = fake_eval(tmp_path)
    page_path = report.write_eval_report(d)
    text = page_path.read_text()
    assert "http://" not in text and "https://" not in text, "the page must not fetch anything"
    page = Page(page_path.resolve().as_uri(), tmp_path / "profile")
    try:
        deadline = time.monotonic() + 60
        # The tab lists the report's URL as soon as its navigation starts, while the document may still be the
        # initial about:blank one (already "complete"): wait for the report's own document to finish loading.
        while page.js("location.protocol + ' ' + document.readyState") != "file: complete":
            assert time.monotonic() < deadline
            time.sleep(0.2)
        # The success table: a header row and the condition's row, with the tasks as columns.
        headers = page.js("Array.from(document.querySelectorAll('table th')).map(e => e.textContent)")
        assert headers[:3] == ["condition", "reach", "push"], headers
        assert page.js("document.querySelectorAll('table tr').length") == 2
        # The chart: an embedded PNG the browser decoded.
        assert page.js("(() => { const i = document.querySelector('img.chart'); return i ? i.naturalWidth : 0 })()") > 300
        # Videos: two, the failure first, and the browser decodes their frames.
        assert page.js("Array.from(document.querySelectorAll('.video')).map(e => e.dataset.success)") == ["false", "true"]
        states = []
        while time.monotonic() < deadline:
            states = page.js("Array.from(document.querySelectorAll('video')).map(v => v.readyState)")
            if len(states) == 2 and min(states) >= 2:
                break
            time.sleep(0.3)
        assert len(states) == 2 and min(states) >= 2, f"videos not decodable: readyState {states}"
        assert page.js("document.querySelector('video').videoWidth") == 128
        shot = page.call("Page.captureScreenshot", format="png")["data"]
    finally:
        page.close()
    from PIL import Image

    img = Image.open(io.BytesIO(base64.b64decode(shot))).convert("L")
    assert img.size[0] >= 1000 and img.size[1] >= 800, img.size
    assert np.asarray(img).std() > 20, "the screenshot is blank"
