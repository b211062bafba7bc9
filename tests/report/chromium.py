"""Render a page in real headless Chromium over the DevTools protocol; layout checks and a screenshot.

The protocol is driven with ``websockets`` (a test dependency already) rather than
playwright, whose Python package wants to download its own browser build: this
uses Debian's ``/usr/bin/chromium`` as installed by ``scripts/install-test-packages``.

Run as a script to take a screenshot for the docs::

    python -m tests.report.chromium RUN_DIR/report.html docs/img/report-paper.png
"""

from __future__ import annotations

import asyncio
import base64
import itertools
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import websockets

CHROMIUM = os.environ.get("UWBLEDGER_CHROMIUM", "/usr/bin/chromium")
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-dev-shm-usage", "--hide-scrollbars", "--remote-debugging-port=0"]

#: measured in the page: elements past the viewport, SVGs without axis titles, SVG texts drawn
#: outside their SVG, and pairs of SVG texts that overlap
LAYOUT_JS = r"""
(() => {
  const vw = document.documentElement.clientWidth;
  const out = {viewport: vw, scrollWidth: document.documentElement.scrollWidth, overflow: [],
               svgs: 0, unlabelled: [], textOutside: [], textOverlap: [], title: document.title};
  for (const el of document.body.querySelectorAll('*')) {
    if (el.closest('svg') && el.tagName.toLowerCase() !== 'svg') continue;
    const r = el.getBoundingClientRect();
    if (r.width > 0 && (r.right > vw + 0.5 || r.left < -0.5))
      out.overflow.push(el.tagName + ' ' + (el.textContent || '').slice(0, 60) + ' right=' + r.right.toFixed(1));
  }
  document.querySelectorAll('svg').forEach((svg, i) => {
    out.svgs++;
    const name = svg.getAttribute('aria-label') || ('svg #' + i);
    const xl = svg.querySelector('text.xlabel'), yl = svg.querySelector('text.ylabel');
    if (!xl || !yl || !xl.textContent.trim() || !yl.textContent.trim()) out.unlabelled.push(name);
    const vb = svg.viewBox.baseVal;
    const boxes = [];
    svg.querySelectorAll('text').forEach(t => {
      if (!t.textContent.trim()) return;
      // rotated labels: use the screen box mapped back to SVG units
      const sr = t.getBoundingClientRect(), sv = svg.getBoundingClientRect();
      const k = vb.width / sv.width;
      const x0 = (sr.left - sv.left) * k, y0 = (sr.top - sv.top) * k;
      const x1 = x0 + sr.width * k, y1 = y0 + sr.height * k;
      if (x0 < -0.5 || y0 < -0.5 || x1 > vb.width + 0.5 || y1 > vb.height + 0.5)
        out.textOutside.push(name + ': "' + t.textContent + '"');
      boxes.push([x0, y0, x1, y1, t.textContent]);
    });
    for (let a = 0; a < boxes.length; a++) for (let b = a + 1; b < boxes.length; b++) {
      const p = boxes[a], q = boxes[b];
      const ix = Math.min(p[2], q[2]) - Math.max(p[0], q[0]), iy = Math.min(p[3], q[3]) - Math.max(p[1], q[1]);
      if (ix > 1 && iy > 1) out.textOverlap.push(name + ': "' + p[4] + '" / "' + q[4] + '"');
    }
  });
  return out;
})()
"""


class Chromium:
    """A headless Chromium with a fresh profile, driven over one DevTools websocket."""

    def __init__(self, width: int = 1280, height: int = 900) -> None:
        if not (Path(CHROMIUM).is_file() and os.access(CHROMIUM, os.X_OK)):
            raise RuntimeError(f"{CHROMIUM} not found: run scripts/install-test-packages")
        self.width, self.height = width, height
        self._ids = itertools.count(1)

    async def __aenter__(self) -> "Chromium":
        self.profile = tempfile.mkdtemp(prefix="uwbledger-chromium-")
        self.proc = subprocess.Popen([CHROMIUM, *FLAGS, f"--user-data-dir={self.profile}", "about:blank"],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        url = await asyncio.wait_for(asyncio.to_thread(self._devtools_url), 60)
        self.ws = await websockets.connect(url, max_size=2 ** 28)
        target = await self.call("Target.createTarget", url="about:blank")
        att = await self.call("Target.attachToTarget", targetId=target["targetId"], flatten=True)
        self.session = att["sessionId"]
        await self.call("Page.enable", session=True)
        await self.call("Emulation.setDeviceMetricsOverride", session=True, width=self.width, height=self.height,
                        deviceScaleFactor=1, mobile=False)
        return self

    def _devtools_url(self) -> str:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            m = re.search(r"DevTools listening on (ws://\S+)", line)
            if m:
                return m.group(1)
        raise RuntimeError(f"chromium exited ({self.proc.wait()}) before opening DevTools")

    async def __aexit__(self, *exc: object) -> None:
        try:
            await self.ws.close()
        finally:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
            shutil.rmtree(self.profile, ignore_errors=True)

    async def call(self, method: str, session: bool = False, **params: Any) -> dict[str, Any]:
        """One protocol command; returns its result (raises on a protocol error)."""
        mid = next(self._ids)
        msg: dict[str, Any] = {"id": mid, "method": method, "params": params}
        if session:
            msg["sessionId"] = self.session
        await self.ws.send(json.dumps(msg))
        while True:
            reply = json.loads(await asyncio.wait_for(self.ws.recv(), 120))
            if reply.get("id") == mid:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})

    async def open(self, path: Path) -> None:
        """Load a local file and wait for its load event."""
        await self.call("Page.navigate", session=True, url=path.resolve().as_uri())
        for _ in range(200):
            state = await self.evaluate("document.readyState")
            if state == "complete":
                return
            await asyncio.sleep(0.05)
        raise RuntimeError(f"{path}: page did not finish loading")

    async def evaluate(self, expr: str) -> Any:
        res = await self.call("Runtime.evaluate", session=True, expression=expr, returnByValue=True)
        if "exceptionDetails" in res:
            raise RuntimeError(f"page script failed: {res['exceptionDetails']}")
        return res["result"].get("value")

    async def screenshot(self, png: Path, max_height: int = 16000) -> tuple[int, int]:
        """Full-page PNG (CSS pixels, capped at ``max_height``); returns (width, height)."""
        m = await self.call("Page.getLayoutMetrics", session=True)
        size = m.get("cssContentSize") or m["contentSize"]
        w, h = int(self.width), int(min(size["height"], max_height))
        shot = await self.call("Page.captureScreenshot", session=True, format="png", captureBeyondViewport=True,
                               clip={"x": 0, "y": 0, "width": w, "height": h, "scale": 1})
        png.parent.mkdir(parents=True, exist_ok=True)
        png.write_bytes(base64.b64decode(shot["data"]))
        return w, h


async def inspect(html: Path, png: Path | None = None, width: int = 1280) -> dict[str, Any]:
    """Open ``html``, return the layout findings of :data:`LAYOUT_JS`; write a screenshot if ``png``."""
    async with Chromium(width=width) as br:
        await br.open(html)
        found = await br.evaluate(LAYOUT_JS)
        if png is not None:
            found["screenshot"] = await br.screenshot(png)
        return found


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit("usage: python -m tests.report.chromium REPORT.html OUT.png")
    res = asyncio.run(inspect(Path(sys.argv[1]), Path(sys.argv[2])))
    print(json.dumps(res, indent=1))
