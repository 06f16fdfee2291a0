#!/usr/bin/env python3
"""Open an HTML report in headless Chromium, save a screenshot, and check what it loaded.

    python3 tools/browser_check.py runs/demo/report.html [--screenshot OUT.png] [--json OUT.json]

Chromium is driven over the DevTools protocol on a pipe (``--remote-debugging-pipe``: JSON
messages separated by NUL bytes on file descriptors 3 and 4), so only the standard library
is needed. The page is opened from its file:// URL in a fresh, empty profile with name
resolution switched off, and the check reports:

- every ``<img>``: whether it loaded (``complete`` and ``naturalWidth > 0``);
- every request the page made for anything but itself and ``data:``, ``about:`` or
  ``blob:`` URLs (another file beside it counts as leaving the file), seen by the
  protocol's network events, by content-security-policy violations, and by a scan of the
  DOM's ``src``/``href`` attributes and of the style sheets' ``url(...)``;
- console errors and uncaught exceptions.

It prints the result as JSON and exits 0 when every image loaded and nothing left the
file, 1 otherwise, and 2 when Chromium could not be run. The screenshot is the full page at
1280 CSS pixels wide (``--width``); ``--slices N`` also saves the first N screen-high
slices beside it (``OUT-1.png`` ...) for reading at full resolution.
"""

from __future__ import annotations

import argparse
import base64
import fcntl
import json
import os
import queue
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

CHROMIUM = "/usr/bin/chromium"
# The flags of the brief, plus the ones that keep a headless run quiet and reproducible.
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-extensions", "--disable-dev-shm-usage", "--no-default-browser-check", "--hide-scrollbars",
         "--mute-audio", "--host-resolver-rules=MAP * ~NOTFOUND", "--remote-debugging-pipe"]
LOCAL_SCHEMES = ("file:", "data:", "about:", "blob:")
MAX_HEIGHT = 30000  # a full-page screenshot taller than this is cut (Chromium's texture limit is near)

# Runs in the page after load: images, the DOM's references and the style sheets' url()s.
PAGE_PROBE = r"""
(() => {
  const imgs = Array.from(document.images).map((im, i) => ({
    index: i, alt: im.alt || "", src: (im.currentSrc || im.src || "").slice(0, 80),
    complete: im.complete, naturalWidth: im.naturalWidth, naturalHeight: im.naturalHeight}));
  const refs = [];
  for (const el of document.querySelectorAll("*")) {
    for (const name of ["src", "href", "srcset", "poster", "data", "action", "background"]) {
      const v = el.getAttribute(name);
      if (v !== null) refs.push({tag: el.tagName.toLowerCase(), attr: name, value: v.slice(0, 200)});
    }
    const st = el.getAttribute("style");
    if (st && /url\(/i.test(st)) refs.push({tag: el.tagName.toLowerCase(), attr: "style", value: st.slice(0, 200)});
  }
  for (const sheet of Array.from(document.styleSheets)) {
    let rules = [];
    try { rules = Array.from(sheet.cssRules); }
    catch (e) { refs.push({tag: "style", attr: "cssRules", value: String(e)}); }
    for (const r of rules) {
      const m = r.cssText.match(/url\([^)]*\)/gi);
      if (m) for (const u of m) refs.push({tag: "style", attr: "url", value: u.slice(0, 200)});
      if (r.type === 3) refs.push({tag: "style", attr: "@import", value: r.href});
    }
  }
  const resources = performance.getEntriesByType("resource").map(e => e.name.slice(0, 200));
  return {title: document.title, images: imgs, references: refs, resources: resources,
          violations: window.__cspViolations || [], width: document.documentElement.scrollWidth,
          height: Math.max(document.body ? document.body.scrollHeight : 0, document.documentElement.scrollHeight)};
})()
"""
# Installed before the page's own code: records content-security-policy violations.
CSP_LISTENER = ("window.__cspViolations = []; document.addEventListener('securitypolicyviolation', "
                "e => window.__cspViolations.push({blocked: String(e.blockedURI).slice(0, 200), "
                "directive: e.violatedDirective}));")


class BrowserError(RuntimeError):
    """Chromium could not be started or stopped answering."""


class Pipe:
    """A DevTools-protocol session with a Chromium child over its debugging pipe."""

    def __init__(self, chromium: str, extra_flags=(), timeout: float = 60.0):
        self.timeout = timeout
        self.profile = tempfile.mkdtemp(prefix="bitnav-chromium-")
        self.log = open(Path(self.profile).with_suffix(".log"), "w+b")  # Chromium's stderr, for errors
        to_child_r, self._to_child = os.pipe()
        self._from_child, from_child_w = os.pipe()
        # the child must find the pipe at descriptors 3 and 4; copy both above 10 first so
        # that neither dup2 below can overwrite the other
        hi_r = fcntl.fcntl(to_child_r, fcntl.F_DUPFD_CLOEXEC, 10)
        hi_w = fcntl.fcntl(from_child_w, fcntl.F_DUPFD_CLOEXEC, 10)
        os.close(to_child_r)
        os.close(from_child_w)

        def wire():  # in the child, before exec: dup2 leaves 3 and 4 inheritable
            os.dup2(hi_r, 3)
            os.dup2(hi_w, 4)

        cmd = [chromium, *FLAGS, f"--user-data-dir={self.profile}", *extra_flags, "about:blank"]
        try:
            self.proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                         stderr=self.log, close_fds=False, preexec_fn=wire)
        except OSError as e:
            self._cleanup()
            raise BrowserError(f"{chromium}: cannot start ({e.strerror or e})") from None
        finally:
            os.close(hi_r)
            os.close(hi_w)
        self._next_id = 0
        self._replies: dict[int, queue.Queue] = {}
        self.events: queue.Queue = queue.Queue()
        self._lock = threading.Lock()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        """Split the child's output on NUL bytes; replies go to their caller, events to a queue."""
        buf = b""
        while True:
            try:
                chunk = os.read(self._from_child, 1 << 16)
            except OSError:
                chunk = b""
            if not chunk:
                self.events.put(None)  # the browser went away
                return
            buf += chunk
            while b"\0" in buf:
                raw, buf = buf.split(b"\0", 1)
                msg = json.loads(raw)
                if "id" in msg:
                    with self._lock:
                        q = self._replies.get(msg["id"])
                    if q is not None:
                        q.put(msg)
                else:
                    self.events.put(msg)

    def call(self, method: str, params: dict | None = None, session: str | None = None) -> dict:
        """Send one command and wait for its reply; a protocol error raises BrowserError."""
        with self._lock:
            self._next_id += 1
            mid = self._next_id
            self._replies[mid] = queue.Queue()
        msg = {"id": mid, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        try:
            os.write(self._to_child, json.dumps(msg).encode() + b"\0")
        except OSError as e:
            raise BrowserError(f"{method}: the browser closed its pipe ({e.strerror}){self.stderr_tail()}") from None
        try:
            reply = self._replies[mid].get(timeout=self.timeout)
        except queue.Empty:
            raise BrowserError(f"{method}: no reply within {self.timeout:.0f} s{self.stderr_tail()}") from None
        finally:
            with self._lock:
                self._replies.pop(mid, None)
        if "error" in reply:
            raise BrowserError(f"{method}: {reply['error'].get('message')}")
        return reply.get("result", {})

    def stderr_tail(self) -> str:
        self.log.flush()
        self.log.seek(0)
        lines = self.log.read().decode(errors="replace").strip().splitlines()
        return f" (chromium: {lines[-1][:200]})" if lines else ""

    def close(self) -> None:
        """Ask the browser to quit, then make sure it has; remove the profile."""
        try:
            self.call("Browser.close")
        except BrowserError:
            pass
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()  # our own child, by its handle
            self.proc.wait(timeout=10)
        self._cleanup()

    def _cleanup(self) -> None:
        for fd in (getattr(self, "_to_child", None), getattr(self, "_from_child", None)):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self.log.close()
        shutil.rmtree(self.profile, ignore_errors=True)
        Path(self.profile).with_suffix(".log").unlink(missing_ok=True)


def _is_local(url: str) -> bool:
    return url == "" or url.startswith("#") or url.lower().startswith(LOCAL_SCHEMES)


def _external_references(refs: list[dict]) -> list[dict]:
    """DOM references that point outside the file: anything but data:, #anchors and the like."""
    out = []
    for r in refs:
        value = r["value"].strip()
        if r["attr"] in ("style", "url"):  # url(...) inside CSS
            inner = value[value.lower().find("url(") + 4:].strip(" '\")") if "url(" in value.lower() else value
            if not _is_local(inner):
                out.append(r)
        elif r["attr"] == "srcset":
            if any(not _is_local(part.strip().split(" ")[0]) for part in value.split(",") if part.strip()):
                out.append(r)
        elif r["attr"] == "cssRules" or not _is_local(value):
            out.append(r)
    return out


def _drain_events(pipe: Pipe, session: str, until: str | None, deadline: float, seen: dict) -> None:
    """Collect network and console events of ``session`` until event ``until`` (or the deadline)."""
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            if until:
                raise BrowserError(f"the page did not fire {until} in time")
            return
        try:
            ev = pipe.events.get(timeout=left if until else min(left, 0.3))
        except queue.Empty:
            if until:
                continue
            return
        if ev is None:
            raise BrowserError(f"the browser exited{pipe.stderr_tail()}")
        if ev.get("sessionId") != session:
            continue
        method, params = ev.get("method"), ev.get("params", {})
        if method == "Network.requestWillBeSent":
            seen["requests"].append(params["request"]["url"][:200])
        elif method == "Network.loadingFailed" and params.get("blockedReason"):
            seen["blocked"].append(params.get("blockedReason"))
        elif method == "Runtime.exceptionThrown":
            seen["errors"].append(params["exceptionDetails"].get("text", "exception")[:200])
        elif method == "Runtime.consoleAPICalled" and params.get("type") == "error":
            seen["errors"].append(" ".join(str(a.get("value", a.get("description", ""))) for a in params["args"])[:200])
        elif method == "Log.entryAdded" and params["entry"].get("level") == "error":
            seen["errors"].append(params["entry"].get("text", "")[:200])
        if until and method == until:
            return


def _screenshot(pipe: Pipe, session: str, out: Path, width: int, height: int, slices: int) -> dict:
    """A full-page PNG at ``width`` CSS pixels (and the first ``slices`` screen-high slices)."""
    full = min(height, MAX_HEIGHT)
    pipe.call("Emulation.setDeviceMetricsOverride",
              {"width": width, "height": full, "deviceScaleFactor": 1, "mobile": False}, session)
    shot = pipe.call("Page.captureScreenshot", {"format": "png", "captureBeyondViewport": True}, session)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_bytes(base64.b64decode(shot["data"]))
    written = [str(out)]
    screen = 1000
    for i in range(min(slices, -(-full // screen))):
        clip = {"x": 0, "y": i * screen, "width": width, "height": min(screen, full - i * screen), "scale": 1}
        part = pipe.call("Page.captureScreenshot", {"format": "png", "clip": clip, "captureBeyondViewport": True},
                         session)
        path = out.with_name(f"{out.stem}-{i + 1}{out.suffix}")
        path.write_bytes(base64.b64decode(part["data"]))
        written.append(str(path))
    return {"screenshot": str(out), "slices": written[1:], "screenshot_height": full, "cut": height > full}


def check_page(html: str | os.PathLike, screenshot: str | os.PathLike | None = None, chromium: str = CHROMIUM,
               width: int = 1280, slices: int = 0, timeout: float = 60.0) -> dict:
    """Load ``html`` in headless Chromium and report its images and outside requests.

    Returns a dict with ``ok``, ``images``, ``broken_images``, ``external_requests``
    (network events and CSP violations), ``external_references`` (DOM and CSS),
    ``errors`` (console and exceptions), ``title``, ``page_height`` and the screenshot paths.
    Raises BrowserError when Chromium cannot be run.
    """
    html = Path(html).resolve()
    if not html.is_file():
        raise FileNotFoundError(f"{html}: no such file")
    if not (os.path.isfile(chromium) and os.access(chromium, os.X_OK)):
        raise BrowserError(f"{chromium}: not found (apt-get install -y chromium)")
    t0 = time.monotonic()
    pipe = Pipe(chromium, timeout=timeout)
    try:
        target = pipe.call("Target.createTarget", {"url": "about:blank"})["targetId"]
        session = pipe.call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        for domain in ("Page", "Network", "Runtime", "Log"):
            pipe.call(f"{domain}.enable", {}, session)
        pipe.call("Page.addScriptToEvaluateOnNewDocument", {"source": CSP_LISTENER}, session)
        pipe.call("Emulation.setDeviceMetricsOverride",
                  {"width": width, "height": 900, "deviceScaleFactor": 1, "mobile": False}, session)
        seen = {"requests": [], "blocked": [], "errors": []}
        pipe.call("Page.navigate", {"url": html.as_uri()}, session)
        deadline = time.monotonic() + timeout
        _drain_events(pipe, session, "Page.loadEventFired", deadline, seen)
        _drain_events(pipe, session, None, min(deadline, time.monotonic() + 1.0), seen)  # late requests
        probe = pipe.call("Runtime.evaluate", {"expression": PAGE_PROBE, "returnByValue": True}, session)
        page = probe["result"]["value"]
        shots = _screenshot(pipe, session, Path(screenshot), width, page["height"], slices) if screenshot else {}
        _drain_events(pipe, session, None, time.monotonic() + 0.3, seen)
        version = pipe.call("Browser.getVersion").get("product", "")
    finally:
        pipe.close()
    broken = [im for im in page["images"] if not (im["complete"] and im["naturalWidth"] > 0)]
    # a request for any other file leaves the file too (a figure next to the page, say)
    own = html.as_uri()
    external = sorted({u for u in seen["requests"] if not _is_local(u) or (u.startswith("file:") and u != own)}
                      | {v["blocked"] for v in page["violations"] if not _is_local(v["blocked"])})
    ext_refs = _external_references(page["references"])
    return {"html": str(html), "ok": not broken and not external and not ext_refs and not page["violations"],
            "chromium": version, "title": page["title"], "images": len(page["images"]),
            "loaded_images": len(page["images"]) - len(broken), "broken_images": broken,
            "requests": len(seen["requests"]), "external_requests": external, "external_references": ext_refs,
            "csp_violations": page["violations"], "errors": seen["errors"], "page_width": page["width"],
            "page_height": page["height"], "seconds": round(time.monotonic() - t0, 2), **shots}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("html", help="the report to open")
    p.add_argument("--screenshot", help="full-page PNG (default: HTML's name with .png)")
    p.add_argument("--json", help="also write the result here")
    p.add_argument("--chromium", default=os.environ.get("CHROMIUM", CHROMIUM))
    p.add_argument("--width", type=int, default=1280)
    p.add_argument("--slices", type=int, default=0, help="also save the first N 1000-px slices of the page")
    p.add_argument("--timeout", type=float, default=60.0)
    args = p.parse_args(argv)
    shot = args.screenshot or str(Path(args.html).with_suffix(".png"))
    try:
        res = check_page(args.html, shot, args.chromium, args.width, args.slices, args.timeout)
    except (BrowserError, FileNotFoundError) as e:
        print(f"browser_check: {e}", file=sys.stderr)
        return 2
    text = json.dumps(res, indent=2)
    print(text)
    if args.json:
        Path(args.json).write_text(text + "\n")
    return 0 if res["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
