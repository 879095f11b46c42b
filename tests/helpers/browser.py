"""Headless Chromium over the DevTools protocol (``--remote-debugging-pipe``), no packages.

``render(url, screenshot)`` loads a page, waits for its load event, and returns what the page
logged as errors (console errors, uncaught exceptions, failed loads), every ``<img>`` with its
``naturalWidth``, and the full-page screenshot as PNG bytes. Chromium reads commands from fd 3
and writes replies to fd 4, each JSON message ended by a NUL byte.
"""

from __future__ import annotations

import base64
import contextlib
import fcntl
import json
import os
import shutil
import subprocess
import tempfile
import time
from dataclasses import dataclass


def find_chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome", "chrome"):
        path = shutil.which(name)
        if path:
            return path
    return None


@dataclass
class PageResult:
    errors: list[str]
    images: list[dict]  # {"src", "naturalWidth", "complete"}
    title: str
    height: int
    png: bytes
    extra: object = None  # the value of ``extra`` evaluated in the page


class _Pipe:
    def __init__(self, write_fd: int, read_fd: int, timeout: float):
        self.write_fd, self.read_fd, self.timeout = write_fd, read_fd, timeout
        self.buffer = b""
        self.next_id = 0
        self.events: list[dict] = []

    def send(self, method: str, params: dict | None = None, session: str | None = None) -> dict:
        self.next_id += 1
        message = {"id": self.next_id, "method": method, "params": params or {}}
        if session:
            message["sessionId"] = session
        os.write(self.write_fd, json.dumps(message).encode() + b"\0")
        while True:
            reply = self.receive()
            if reply.get("id") == self.next_id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply.get("result", {})
            self.events.append(reply)

    def receive(self) -> dict:
        deadline = time.monotonic() + self.timeout
        while b"\0" not in self.buffer:
            if time.monotonic() > deadline:
                raise TimeoutError("no reply from chromium")
            chunk = os.read(self.read_fd, 1 << 20)
            if not chunk:
                raise RuntimeError("chromium closed the pipe")
            self.buffer += chunk
        message, self.buffer = self.buffer.split(b"\0", 1)
        return json.loads(message)

    def wait_for(self, method: str, session: str) -> None:
        while not any(
            e.get("method") == method and e.get("sessionId") == session for e in self.events
        ):
            self.events.append(self.receive())


def _as_fds_3_and_4(commands: int, replies: int) -> None:
    # Move both out of the way first: either may itself be fd 3 or 4.
    commands, replies = (
        fcntl.fcntl(commands, fcntl.F_DUPFD, 10),
        fcntl.fcntl(replies, fcntl.F_DUPFD, 10),
    )
    os.dup2(commands, 3)
    os.dup2(replies, 4)


def render(
    url: str, width: int = 1400, timeout: float = 60.0, extra: str | None = None
) -> PageResult:
    chromium = find_chromium()
    if chromium is None:
        raise RuntimeError("chromium not found")
    to_chrome_r, to_chrome_w = os.pipe()
    from_chrome_r, from_chrome_w = os.pipe()
    profile = tempfile.mkdtemp(prefix="xdg-chromium-")
    # Chromium expects its ends of the pipes as fd 3 (commands) and fd 4 (replies).
    process = subprocess.Popen(
        [
            chromium,
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--no-first-run",
            "--disable-extensions",
            "--disable-background-networking",
            f"--user-data-dir={profile}",
            "--remote-debugging-pipe",
            "about:blank",
        ],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        pass_fds=(3, 4),
        preexec_fn=lambda: _as_fds_3_and_4(to_chrome_r, from_chrome_w),
    )
    os.close(to_chrome_r)
    os.close(from_chrome_w)
    pipe = _Pipe(to_chrome_w, from_chrome_r, timeout)
    try:
        target = pipe.send("Target.createTarget", {"url": "about:blank"})["targetId"]
        session = pipe.send("Target.attachToTarget", {"targetId": target, "flatten": True})[
            "sessionId"
        ]
        for domain in ("Page", "Runtime", "Log"):
            pipe.send(f"{domain}.enable", session=session)
        pipe.send(
            "Emulation.setDeviceMetricsOverride",
            {"width": width, "height": 900, "deviceScaleFactor": 1, "mobile": False},
            session,
        )
        pipe.events.clear()
        pipe.send("Page.navigate", {"url": url}, session)
        pipe.wait_for("Page.loadEventFired", session)
        probe = (
            "JSON.stringify({title: document.title, height: document.documentElement.scrollHeight,"
            " images: Array.from(document.images).map(i => ({src: i.getAttribute('src'),"
            " naturalWidth: i.naturalWidth, complete: i.complete}))})"
        )
        value = pipe.send("Runtime.evaluate", {"expression": probe, "returnByValue": True}, session)
        tall = int(json.loads(value["result"]["value"])["height"])
        # The whole page in one viewport, so that the screenshot lays out as measured.
        pipe.send(
            "Emulation.setDeviceMetricsOverride",
            {"width": width, "height": tall, "deviceScaleFactor": 1, "mobile": False},
            session,
        )
        value = pipe.send("Runtime.evaluate", {"expression": probe, "returnByValue": True}, session)
        state = json.loads(value["result"]["value"])
        extra_value = None
        if extra is not None:
            reply = pipe.send(
                "Runtime.evaluate", {"expression": extra, "returnByValue": True}, session
            )
            extra_value = reply["result"].get("value")
        height = int(state["height"])
        shot = pipe.send(
            "Page.captureScreenshot",
            {
                "format": "png",
                "captureBeyondViewport": True,
                "clip": {"x": 0, "y": 0, "width": width, "height": height, "scale": 1},
            },
            session,
        )
        errors = []
        for event in pipe.events:
            method, params = event.get("method"), event.get("params", {})
            if method == "Runtime.consoleAPICalled" and params.get("type") in ("error", "assert"):
                errors.append(
                    " ".join(str(a.get("value", a.get("description"))) for a in params["args"])
                )
            elif method == "Runtime.exceptionThrown":
                errors.append(params["exceptionDetails"].get("text", "exception"))
            elif method == "Log.entryAdded" and params["entry"].get("level") == "error":
                entry = params["entry"]
                errors.append(f"{entry.get('text')} {entry.get('url', '')}".strip())
        return PageResult(
            errors,
            state["images"],
            state["title"],
            height,
            base64.b64decode(shot["data"]),
            extra_value,
        )
    finally:
        with contextlib.suppress(Exception):  # it may be gone already
            pipe.send("Browser.close")
        try:
            process.wait(timeout=10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
        os.close(to_chrome_w)
        os.close(from_chrome_r)
        shutil.rmtree(profile, ignore_errors=True)
