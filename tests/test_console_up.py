"""``t2h up --sim`` starts the operator's console with the other services and prints its address; the
page it serves shows every service alive; SIGINT stops it with the rest (exit code 0)."""
from __future__ import annotations

import asyncio
import json
import re
import signal
import subprocess
import sys
import time

import aiohttp
import pytest

from .util import ROOT, free_port, wait_until

pytestmark = [pytest.mark.integration, pytest.mark.timeout(150)]


async def services_alive(base: str, want: set[str], timeout_s: float) -> set[str]:
    """Open the console's WebSocket as its page does and wait until ``want`` are all alive."""
    seen: set[str] = set()
    deadline = time.monotonic() + timeout_s
    async with aiohttp.ClientSession() as http:
        while True:  # the address is printed when the console starts; it serves once it has its session
            try:
                async with http.get(base + "/") as r:
                    assert r.status == 200 and "T2H console" in await r.text()
                    break
            except aiohttp.ClientConnectionError:
                assert time.monotonic() < deadline, "the console never served its page"
                await asyncio.sleep(0.2)
        async with http.ws_connect(base + "/ws", headers={"Origin": base}) as ws:
            while not want <= seen and time.monotonic() < deadline:
                m = await ws.receive(timeout=max(0.1, deadline - time.monotonic()))
                if m.type != aiohttp.WSMsgType.TEXT:
                    break
                msg = json.loads(m.data)
                if msg["type"] == "state":
                    seen = {r["service"] for r in msg["services"] if r["status"] == "alive"}
    return seen


def test_up_sim_starts_the_console_and_prints_its_address(tmp_path):
    zport, qport, cport = free_port(), free_port(), free_port()
    out_path = tmp_path / "up.out"
    log = open(out_path, "w+")
    p = subprocess.Popen([sys.executable, "-m", "t2h", "up", "--sim", "--router", f"tcp/127.0.0.1:{zport}",
                          "--quest-host", "127.0.0.1", "--quest-port", str(qport), "--console-port", str(cport), "--webxr-port", "0",
                          "--logs", str(tmp_path / "logs")], cwd=ROOT, stdout=log, stderr=subprocess.STDOUT, text=True)
    try:
        line = wait_until(lambda: re.search(r"Operator console: (http://127\.0\.0\.1:\d+)/", out_path.read_text())
                          or p.poll() is not None, timeout=40, what="the console's address")
        assert p.poll() is None, out_path.read_text()
        base = line.group(1)
        assert base == f"http://127.0.0.1:{cport}"
        want = {"sensor", "haptics", "autonomy", "commander", "world", "quest_bridge", "console"}
        seen = asyncio.run(services_alive(base, want, timeout_s=60))
        assert want <= seen, f"alive on the page: {sorted(seen)}"
        p.send_signal(signal.SIGINT)
        assert p.wait(30) == 0
        stopped = [ln for ln in out_path.read_text().splitlines() if ln.startswith("stopped:")]
        assert stopped and "console=0" in stopped[0], out_path.read_text()
    finally:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(5)
        log.close()
