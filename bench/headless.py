"""A page in headless chromium, driven over the DevTools protocol on a pipe
(`--remote-debugging-pipe`: JSON messages ending in a NUL byte, read from fd 3, written
to fd 4), so no websocket library is needed: evaluate JavaScript in the page, awaiting
its promises. Used by the studio's test and benchmark (outputs/studio.py)."""
from __future__ import annotations

import json
import os
import shutil
import subprocess
import time

__all__ = ["BROWSER", "HeadlessPage"]

BROWSER = next((shutil.which(b) for b in ("chromium", "chromium-browser", "google-chrome") if shutil.which(b)), None)


class HeadlessPage:
    """One page of a headless chromium at `url`; `evaluate(js)` returns the value of the
    expression (a promise awaited). Close it (or use `with`)."""

    def __init__(self, url, profile_dir, timeout=120.0, window="1200,800"):
        if BROWSER is None:
            raise RuntimeError("no chromium installed")
        self.timeout = timeout
        to_r, to_w = os.pipe()
        from_r, from_w = os.pipe()
        for fd in (to_r, from_w):
            os.set_inheritable(fd, True)

        def child_fds():  # chromium reads commands on fd 3 and writes answers on fd 4
            os.dup2(to_r, 3)
            os.dup2(from_w, 4)

        env = dict(os.environ, HOME=profile_dir)
        self.proc = subprocess.Popen(
            [BROWSER, "--headless", "--no-sandbox", "--disable-gpu", "--use-angle=swiftshader",
             "--enable-unsafe-swiftshader", f"--window-size={window}", "--remote-debugging-pipe",
             f"--user-data-dir={os.path.join(profile_dir, 'chromium-profile')}", "about:blank"],
            # close_fds would run after preexec_fn and close fds 3 and 4 again
            close_fds=False, preexec_fn=child_fds, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
        os.close(to_r)
        os.close(from_w)
        self.w, self.r = os.fdopen(to_w, "wb", buffering=0), os.fdopen(from_r, "rb", buffering=0)
        self.buf, self.next_id = b"", 0
        target = self.call("Target.createTarget", {"url": "about:blank"})["targetId"]
        self.session = self.call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        self.call("Page.enable", session=True)
        self.call("Runtime.enable", session=True)
        self.call("Page.navigate", {"url": url}, session=True)
        self._wait_event("Page.loadEventFired")

    def _read_message(self):
        while b"\0" not in self.buf:
            chunk = self.r.read(1 << 16)
            if not chunk:
                raise RuntimeError("chromium closed the pipe")
            self.buf += chunk
        msg, self.buf = self.buf.split(b"\0", 1)
        return json.loads(msg)

    def _wait_event(self, method):
        deadline = time.monotonic() + self.timeout
        while time.monotonic() < deadline:
            if self._read_message().get("method") == method:
                return
        raise TimeoutError(method)

    def call(self, method, params=None, session=False):
        self.next_id += 1
        msg = {"id": self.next_id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = self.session
        self.w.write(json.dumps(msg).encode() + b"\0")
        while True:
            answer = self._read_message()
            if answer.get("id") == self.next_id:
                if "error" in answer:
                    raise RuntimeError(f"{method}: {answer['error']}")
                return answer["result"]

    def evaluate(self, expression):
        """The value of a JavaScript expression in the page (a promise is awaited)."""
        out = self.call("Runtime.evaluate", {"expression": expression, "awaitPromise": True, "returnByValue": True},
                        session=True)
        if "exceptionDetails" in out:
            raise RuntimeError(f"page: {out['exceptionDetails'].get('exception', {}).get('description')}")
        return out["result"].get("value")

    def close(self):
        try:
            self.w.close()
            self.r.close()
        finally:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
