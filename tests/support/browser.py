"""Headless Chromium driven over the DevTools protocol: open a page, collect what it logs.

Used by tests/browser: the report page is opened as a person would open it
(``file://``), and every console message, uncaught exception, log entry and
network request the page causes is collected, so a test can say "no console
error, nothing fetched from outside" and keep a full-page screenshot.

Chromium is Debian's ``chromium`` package (``scripts/install_browser.sh``).
:func:`find_chromium` returns its path or None; the process is started with
its own profile folder, listens for DevTools on a port the kernel picks
(read back from ``DevToolsActivePort``) and is ended by its PID.

Run as a script it writes the screenshot of a page that a person looks at (the
one docs/analysis.md shows is made so)::

    .venv/bin/python tests/support/browser.py docs/analysis/report.html docs/analysis/report.png

It fails (exit 1, the errors named) when the page logs a console error or
fetches anything but ``data:`` URLs, and writes no screenshot then.
"""

from __future__ import annotations

import argparse
import base64
import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path
from typing import Any, Sequence

CANDIDATES = ("chromium", "chromium-browser", "google-chrome")
FLAGS = ("--headless=new", "--disable-gpu", "--no-first-run", "--no-default-browser-check",
         "--disable-extensions", "--disable-background-networking", "--disable-sync",
         "--disable-component-update", "--disable-default-apps", "--mute-audio",
         "--hide-scrollbars", "--remote-debugging-address=127.0.0.1",
         "--remote-debugging-port=0", "--window-size=1280,1000")


def find_chromium() -> str | None:
    """Return the Chromium executable (``PM_CHROMIUM`` or the first on PATH), or None."""
    explicit = os.environ.get("PM_CHROMIUM")
    if explicit:
        return explicit
    for name in CANDIDATES:
        path = shutil.which(name)
        if path:
            return path
    return None


class HeadlessChromium:
    """One Chromium process and one page over the DevTools protocol (a context manager)."""

    def __init__(self, executable: str, timeout: float = 60.0) -> None:
        from websockets.sync.client import connect

        self.timeout = timeout
        self._profile = tempfile.mkdtemp(prefix="pm_chromium_")
        flags = list(FLAGS)
        if os.geteuid() == 0:
            flags.append("--no-sandbox")  # Chromium refuses to run as root with its sandbox
        # a file, not a pipe: Chromium's chatter on stderr would fill a pipe and block it
        self._stderr = tempfile.TemporaryFile()
        self.process = subprocess.Popen(
            [executable, *flags, f"--user-data-dir={self._profile}", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=self._stderr, start_new_session=True)
        self._ws: Any = None
        self._connection = contextlib.ExitStack()
        self._next_id = 0
        self.events: list[dict[str, Any]] = []
        try:
            port = self._wait_for_port()
            targets = json.loads(urllib.request.urlopen(
                f"http://127.0.0.1:{port}/json/list", timeout=timeout).read())
            page = next(t for t in targets if t.get("type") == "page")
            self._ws = self._connection.enter_context(
                connect(page["webSocketDebuggerUrl"], max_size=None, open_timeout=timeout))
        except BaseException:
            self.close()
            raise

    def _wait_for_port(self) -> int:
        marker = Path(self._profile) / "DevToolsActivePort"
        deadline = time.monotonic() + self.timeout
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                self._stderr.seek(0)
                err = self._stderr.read().decode(errors="replace")
                raise RuntimeError(f"chromium exited with {self.process.returncode}: "
                                   f"{err[-2000:]}")
            if marker.is_file():
                lines = marker.read_text().split()
                if lines:
                    return int(lines[0])
            time.sleep(0.05)  # polling a file the browser writes once
        raise TimeoutError(f"chromium did not open its DevTools port within {self.timeout} s")

    def call(self, method: str, **params: Any) -> dict[str, Any]:
        """Send one DevTools command and return its result (events are kept meanwhile)."""
        self._next_id += 1
        ident = self._next_id
        self._ws.send(json.dumps({"id": ident, "method": method, "params": params}))
        deadline = time.monotonic() + self.timeout
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise TimeoutError(f"no answer to {method} within {self.timeout} s")
            message = json.loads(self._ws.recv(timeout=remaining))
            if message.get("id") == ident:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error']}")
                return message.get("result", {})
            if "method" in message:
                self.events.append(message)

    def wait_for_event(self, method: str) -> dict[str, Any]:
        """Return the first event ``method`` (already received or the next to come)."""
        for event in self.events:
            if event["method"] == method:
                return event
        deadline = time.monotonic() + self.timeout
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise TimeoutError(f"no {method} within {self.timeout} s")
            message = json.loads(self._ws.recv(timeout=remaining))
            if "method" in message:
                self.events.append(message)
                if message["method"] == method:
                    return message

    def open(self, url: str) -> None:
        """Load ``url`` with console, log, exceptions and network events recorded."""
        for domain in ("Page", "Runtime", "Log", "Network"):
            self.call(f"{domain}.enable")
        self.call("Page.navigate", url=url)
        self.wait_for_event("Page.loadEventFired")

    def evaluate(self, expression: str) -> Any:
        """Return the value of a JavaScript expression in the page."""
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        if "exceptionDetails" in result:
            raise RuntimeError(f"{expression}: {result['exceptionDetails']}")
        return result["result"].get("value")

    def console_errors(self) -> list[str]:
        """Every console error, uncaught exception and error log entry the page caused."""
        errors = []
        for event in self.events:
            method, params = event["method"], event.get("params", {})
            if method == "Runtime.consoleAPICalled" and params.get("type") in ("error",
                                                                               "assert"):
                errors.append(f"console.{params['type']}: {params.get('args')}")
            elif method == "Runtime.exceptionThrown":
                errors.append(f"exception: {params.get('exceptionDetails')}")
            elif method == "Log.entryAdded" and params.get("entry", {}).get("level") == "error":
                entry = params["entry"]
                errors.append(f"log ({entry.get('source')}): {entry.get('text')} "
                              f"{entry.get('url', '')}")
        return errors

    def requested_urls(self) -> list[str]:
        """Every URL the page asked the network stack for."""
        return [e["params"]["request"]["url"] for e in self.events
                if e["method"] == "Network.requestWillBeSent"]

    def screenshot(self, path: Path) -> Path:
        """Save a full-page PNG screenshot of the page."""
        metrics = self.call("Page.getLayoutMetrics")
        size = metrics.get("cssContentSize") or metrics["contentSize"]
        shot = self.call("Page.captureScreenshot", format="png", captureBeyondViewport=True,
                         clip={"x": 0, "y": 0, "width": size["width"],
                               "height": size["height"], "scale": 1})
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(base64.b64decode(shot["data"]))
        return path

    def close(self) -> None:
        """End the browser (its whole process group, by PID) and remove its profile."""
        try:
            self._connection.close()
        except Exception:  # noqa: BLE001 - closing a socket the browser may have dropped
            pass
        if self.process.poll() is None:
            os.killpg(self.process.pid, signal.SIGTERM)
            try:
                self.process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                os.killpg(self.process.pid, signal.SIGKILL)
                self.process.wait(timeout=10)
        self._stderr.close()
        shutil.rmtree(self._profile, ignore_errors=True)

    def __enter__(self) -> "HeadlessChromium":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def page_problems(browser: HeadlessChromium) -> list[str]:
    """Return what is wrong with an opened page: console errors, fetches from outside it."""
    problems = list(browser.console_errors())
    problems += [f"fetched {url}" for url in browser.requested_urls()[1:]
                 if not url.startswith("data:")]
    return problems


def main(argv: Sequence[str] | None = None) -> int:
    """Open PAGE in headless Chromium and write its full-page screenshot to PNG."""
    parser = argparse.ArgumentParser(prog="tests/support/browser.py", description=main.__doc__)
    parser.add_argument("page", type=Path, help="an HTML file (opened as file://)")
    parser.add_argument("png", type=Path, help="where the screenshot goes")
    args = parser.parse_args(argv)
    executable = find_chromium()
    if executable is None:
        print("no Chromium on PATH: scripts/install_browser.sh (or PM_CHROMIUM=/path)",
              file=sys.stderr)
        return 2
    if not args.page.is_file():
        print(f"{args.page}: no such file", file=sys.stderr)
        return 2
    page = args.page.resolve()
    with HeadlessChromium(executable) as browser:
        browser.open(page.as_uri())
        problems = page_problems(browser)
        if problems:
            print(f"{args.page}: not written, the page has problems:", *problems,
                  sep="\n  ", file=sys.stderr)
            return 1
        browser.screenshot(args.png)
    print(f"wrote {args.png}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
