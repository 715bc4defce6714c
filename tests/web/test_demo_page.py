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
            pages = [t for t in httpx.get(f"http://127.0.0.1:{port}/json/list", timeout=1).json() if t["type"] == "page"]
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
    assert stats["model"] == "cmu-small-t25"  # the CMU clip's one-pass 25-frame model, not an ensemble
    assert stats["halos"] >= 10  # the radii at 0.9 drawn around the predicted joints
    assert 0 < stats["mpjpeMm"] < 300 and stats["latencyMs"] < 1000
    image = Image.open(io.BytesIO(png)).convert("RGB")
    pixels = list(image.getdata())
    red = sum(1 for r, g, b in pixels if r > 180 and g < 90 and b < 90)
    blue = sum(1 for r, g, b in pixels if b > 150 and r < 80 and g < 160)
    assert red > 300 and blue > 300, (red, blue)  # predicted and true skeletons were drawn
    # MGCN_SCREENSHOT=docs/demo.png refreshes the README's picture
    image.save(os.environ.get("MGCN_SCREENSHOT", tmp_path / "demo.png"))
