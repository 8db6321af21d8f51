"""Open a Rerun recording in Rerun's web viewer in headless Chromium and save a screenshot.

    python scripts/web_viewer_screenshot.py RUN.rrd OUT.png [--wait SECONDS]

Needs the viewer extra and Debian's ``chromium`` package (``apt-get install -y chromium``). The
SDK's ``rerun`` serves the recording and the web viewer on 127.0.0.1 only, with Rerun's
analytics off (``warp_touch.viewer.viewer_env``); Chromium runs headless with its software
WebGL (SwiftShader) and no network features, driven through the DevTools protocol on a pipe
(standard library only). The page needs tens of seconds of real time to load the viewer.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import subprocess
import tempfile
import time
import urllib.request

from warp_touch.viewer import rerun_executable, viewer_env

WEB_PORT = 9190
GRPC_PORT = 9976
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--enable-unsafe-swiftshader", "--use-angle=swiftshader", "--window-size=1280,720",
                  "--remote-debugging-pipe"]


class DevTools:
    """The DevTools protocol over Chromium's ``--remote-debugging-pipe`` (fd 3 in, fd 4 out)."""

    def __init__(self, url: str, user_data_dir: str):
        to_chrome, self._write = os.pipe()
        self._read, from_chrome = os.pipe()

        def fds() -> None:
            os.dup2(to_chrome, 3)
            os.dup2(from_chrome, 4)

        self.proc = subprocess.Popen(["chromium", *CHROMIUM_FLAGS, f"--user-data-dir={user_data_dir}", url],
                                     preexec_fn=fds, close_fds=False,  # closing runs after preexec_fn
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        os.close(to_chrome)
        os.close(from_chrome)
        self._buffer = b""
        self._id = 0

    def call(self, method: str, session: str | None = None, **params) -> dict:
        self._id += 1
        message = {"id": self._id, "method": method, "params": params}
        if session:
            message["sessionId"] = session
        os.write(self._write, json.dumps(message).encode() + b"\0")
        while True:
            while b"\0" not in self._buffer:
                chunk = os.read(self._read, 1 << 20)
                if not chunk:
                    raise RuntimeError(f"chromium closed the DevTools pipe during {method}")
                self._buffer += chunk
            raw, self._buffer = self._buffer.split(b"\0", 1)
            reply = json.loads(raw)
            if reply.get("id") == self._id:
                if "error" in reply:
                    raise RuntimeError(f"{method}: {reply['error']}")
                return reply["result"]

    def close(self) -> None:
        self.proc.terminate()
        self.proc.wait()


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("rrd")
    p.add_argument("out")
    p.add_argument("--wait", type=float, default=60.0, help="seconds to let the viewer load and draw")
    args = p.parse_args()
    server = subprocess.Popen([rerun_executable(), args.rrd, "--web-viewer", "--bind", "127.0.0.1", "--web-viewer-port",
                               str(WEB_PORT), "--port", str(GRPC_PORT)], env=dict(viewer_env(), BROWSER="true"),
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        for _ in range(120):
            try:
                urllib.request.urlopen(f"http://127.0.0.1:{WEB_PORT}/", timeout=2)
                break
            except OSError:
                time.sleep(1)
        url = f"http://127.0.0.1:{WEB_PORT}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A{GRPC_PORT}%2Fproxy"
        with tempfile.TemporaryDirectory() as profile:
            chrome = DevTools(url, profile)
            try:
                targets = chrome.call("Target.getTargets")["targetInfos"]
                page = next(t for t in targets if t["type"] == "page")
                session = chrome.call("Target.attachToTarget", targetId=page["targetId"], flatten=True)["sessionId"]
                time.sleep(args.wait)
                shot = chrome.call("Page.captureScreenshot", session=session, format="png")
            finally:
                chrome.close()
        with open(args.out, "wb") as f:
            f.write(base64.b64decode(shot["data"]))
        print(f"screenshot -> {args.out}")
    finally:
        server.terminate()
        server.wait()


if __name__ == "__main__":
    main()
