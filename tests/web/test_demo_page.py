"""The demo page in a real headless Chromium, driven over the DevTools protocol."""

from __future__ import annotations

import asyncio
import base64
import io
import json
import os
import shutil
import subprocess
import tempfile
import time

import httpx
import pytest
import websockets
from PIL import Image

from tests.conftest import free_port

pytestmark = pytest.mark.browser

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture
def browser():
    if CHROMIUM is None:
        pytest.skip("no chromium on this machine (apt-get install chromium); .ci/run installs it")
    port = free_port()
    profile = tempfile.mkdtemp(prefix="mgcn-chromium-")
    process = subprocess.Popen([CHROMIUM, "--headless=new", "--no-sandbox", "--disable-gpu", "--no-first-run",
                                f"--remote-debugging-port={port}", f"--user-data-dir={profile}",
                                "--window-size=1100,900", "about:blank"],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            targets = httpx.get(f"http://127.0.0.1:{port}/json/list", timeout=1).json()
            pages = [t for t in targets if t["type"] == "page"]
            if pages:
                break
        except httpx.HTTPError:
            time.sleep(0.2)
    else:
        process.kill()
        pytest.fail("chromium did not start")
    yield pages[0]["webSocketDebuggerUrl"]
    process.kill()
    process.wait()
    shutil.rmtree(profile, ignore_errors=True)


class DevTools:
    def __init__(self, ws) -> None:
        self.ws, self.next_id = ws, 0

    async def call(self, method: str, **params):
        self.next_id += 1
        await self.ws.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:
            message = json.loads(await self.ws.recv())
            if message.get("id") == self.next_id:
                if "error" in message:
                    raise RuntimeError(message["error"])
                return message["result"]

    async def evaluate(self, expression: str):
        result = await self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        return result["result"].get("value")


CANVAS_PIXELS = """JSON.stringify(["front", "side"].map((id) => {
  const canvas = document.getElementById(id);
  const data = canvas.getContext("2d").getImageData(0, 0, canvas.width, canvas.height).data;
  let painted = 0, grey = 0;
  for (let i = 0; i < data.length; i += 4) {
    if (data[i + 3] === 0) continue;
    painted += 1;
    if ([0, 1, 2].every((c) => Math.abs(data[i + c] - 0x88) < 40)) grey += 1;
  }
  return { painted, grey };
}))"""


def test_demo_page_draws_the_clips_first_frame_before_play(start_server, browser):
    """Without ?autoplay and without Play: both canvases show the clip's first frame, and nothing streams."""
    _, base, _ = start_server()

    async def drive() -> tuple[dict, str, list[dict]]:
        async with websockets.connect(browser, max_size=2**26) as ws:
            tools = DevTools(ws)
            await tools.call("Page.enable")
            await tools.call("Page.navigate", url=f"{base}/")
            stats, status = {}, ""
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                stats = json.loads(await tools.evaluate("JSON.stringify(window.demoStats || {})") or "{}")
                status = await tools.evaluate("document.getElementById('status') ? "
                                              "document.getElementById('status').textContent : ''")
                if status == "ready" or stats.get("error"):
                    break
                await asyncio.sleep(0.25)
            await asyncio.sleep(1.0)  # were the page to stream by itself, it would have begun by now
            stats = json.loads(await tools.evaluate("JSON.stringify(window.demoStats)"))
            return stats, status, json.loads(await tools.evaluate(CANVAS_PIXELS))

    stats, status, canvases = asyncio.run(drive())
    assert status == "ready" and stats["error"] is None, (status, stats)
    assert not stats["connected"] and stats["predictions"] == 0 and stats["drawn"] == 0  # nothing played
    for canvas in canvases:  # the grey skeleton of the first frame on each view, drawn before any prediction
        assert canvas["painted"] > 300 and canvas["grey"] > 0.8 * canvas["painted"], canvases
    assert stats["previewed"]


@pytest.mark.slow
def test_demo_page_connects_predicts_and_draws(start_server, browser, tmp_path):
    _, base, _ = start_server()

    async def drive() -> tuple[dict, bytes]:
        async with websockets.connect(browser, max_size=2**26) as ws:
            tools = DevTools(ws)
            await tools.call("Page.enable")
            await tools.call("Page.navigate", url=f"{base}/?autoplay")
            stats = {}
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                stats = json.loads(await tools.evaluate("JSON.stringify(window.demoStats || {})") or "{}")
                if stats.get("predictions", 0) >= 20 and stats.get("mpjpeMm") is not None:
                    break
                await asyncio.sleep(0.25)
            shot = await tools.call("Page.captureScreenshot", format="png")
            return stats, base64.b64decode(shot["data"])

    stats, png = asyncio.run(drive())
    assert stats.get("error") is None, stats
    assert stats["connected"] and stats["predictions"] >= 20 and stats["drawn"] >= 20
    assert stats["model"] == "cmu-small-t25-joined"  # the CMU clip's joined 25-frame model, not an ensemble
    assert stats["halos"] >= 10  # the radii at 0.9 drawn around the predicted joints
    assert 0 <= stats["observedCoverage"] <= 1  # how often the stream's radii held at the horizon, so far
    assert 0 < stats["mpjpeMm"] < 300 and stats["latencyMs"] > 0  # measured for an answered pose, not judged
    image = Image.open(io.BytesIO(png)).convert("RGB")
    pixels = list(image.getdata())
    red = sum(1 for r, g, b in pixels if r > 180 and g < 90 and b < 90)
    blue = sum(1 for r, g, b in pixels if b > 150 and r < 80 and g < 160)
    assert red > 300 and blue > 300, (red, blue)  # predicted and true skeletons were drawn
    # MGCN_SCREENSHOT=docs/demo.png refreshes the README's picture
    image.save(os.environ.get("MGCN_SCREENSHOT", tmp_path / "demo.png"))
