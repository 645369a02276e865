#!/usr/bin/env python3
"""Opens a `vlaps-host report` page in headless Chromium, takes screenshots,
and clicks its search-tree viewer open, through the DevTools protocol.

    .deps/torch-venv/bin/python tools/report/screenshot.py REPORT/index.html OUT_DIR

Writes OUT_DIR/report.png (the top of the page), OUT_DIR/trees-closed.png and
OUT_DIR/trees-open.png (the tree viewer before and after the clicks), and
prints what the clicks changed. Chromium comes from Debian (`tools/setup
report`); the clicks are real mouse events at the buttons' positions, so the
page's own handlers open the nodes. Exits 1 if the page has no tree viewer
or a click does not change the page as it should.
"""
import argparse
import base64
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

from websockets.sync.client import connect


class DevTools:
    """One page target of a Chromium started here."""

    def __init__(self, width: int, height: int):
        self.profile = tempfile.mkdtemp(prefix="vlaps-chromium-")
        browser = shutil.which("chromium") or shutil.which("chromium-browser")
        if browser is None:
            sys.exit("chromium not found: run `tools/setup report` (Debian's chromium)")
        self.process = subprocess.Popen(
            [browser, "--headless=new", "--no-sandbox", "--disable-gpu", "--hide-scrollbars", "--remote-debugging-port=0",
             f"--user-data-dir={self.profile}", f"--window-size={width},{height}", "about:blank"],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        port = None
        deadline = time.time() + 60
        while port is None and time.time() < deadline:
            line = self.process.stderr.readline()
            if not line and self.process.poll() is not None:
                sys.exit(f"chromium exited with {self.process.returncode} before its DevTools server started")
            match = re.search(r"DevTools listening on ws://[^:]+:(\d+)/", line)
            port = match and int(match.group(1))
        if port is None:
            sys.exit("chromium did not start its DevTools server within 60 s")
        targets = json.load(urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list"))
        page = next(t for t in targets if t["type"] == "page")
        self.socket = connect(page["webSocketDebuggerUrl"], max_size=None)
        self.next_id = 0
        self.events = []

    def call(self, method: str, **params):
        self.next_id += 1
        self.socket.send(json.dumps({"id": self.next_id, "method": method, "params": params}))
        while True:
            message = json.loads(self.socket.recv(timeout=60))
            if message.get("id") == self.next_id:
                if "error" in message:
                    raise RuntimeError(f"{method}: {message['error']}")
                return message.get("result", {})
            self.events.append(message)

    def wait_for(self, event: str, timeout: float = 60):
        deadline = time.time() + timeout
        while time.time() < deadline:
            if any(e.get("method") == event for e in self.events):
                return
            self.events.append(json.loads(self.socket.recv(timeout=deadline - time.time())))
        raise TimeoutError(event)

    def evaluate(self, expression: str):
        result = self.call("Runtime.evaluate", expression=expression, returnByValue=True)
        if "exceptionDetails" in result:
            raise RuntimeError(f"{expression}: {result['exceptionDetails']}")
        return result["result"].get("value")

    def click(self, selector: str) -> bool:
        """A real mouse click at the centre of the first element `selector` finds."""
        box = self.evaluate(f"""(() => {{
            const e = document.querySelector({json.dumps(selector)});
            if (!e) return null;
            e.scrollIntoView({{block: "center"}});
            const r = e.getBoundingClientRect();
            return [r.x + r.width / 2, r.y + r.height / 2];
        }})()""")
        if box is None:
            return False
        for kind in ("mousePressed", "mouseReleased"):
            self.call("Input.dispatchMouseEvent", type=kind, x=box[0], y=box[1], button="left", clickCount=1)
        return True

    def screenshot(self, path: Path, selector: str | None = None):
        params = {"format": "png"}
        if selector:
            rect = self.evaluate(f"""(() => {{
                const e = document.querySelector({json.dumps(selector)});
                e.scrollIntoView({{block: "start"}});
                const r = e.getBoundingClientRect();
                return [r.x + window.scrollX, r.y + window.scrollY, r.width, Math.min(r.height, 1600)];
            }})()""")
            params.update(clip={"x": rect[0], "y": rect[1], "width": rect[2], "height": rect[3], "scale": 1}, captureBeyondViewport=True)
        path.write_bytes(base64.b64decode(self.call("Page.captureScreenshot", **params)["data"]))

    def close(self):
        self.socket.close()
        self.process.terminate()
        self.process.wait(timeout=30)
        shutil.rmtree(self.profile, ignore_errors=True)


OPEN = "document.querySelectorAll(\"#tree-view li[data-open='1']\").length"
# Rows a reader sees: those not inside a closed node's (hidden) list.
SHOWN = "Array.from(document.querySelectorAll('#tree-view li')).filter((li) => !li.closest('ul[hidden]')).length"
# Nodes with children that a click on + would open.
CLOSED_WITH_CHILDREN = "#tree-view li:not([data-open='1']) > .tree-node > .tree-toggle:not([disabled])"
CLOSED_COUNT = f"Array.from(document.querySelectorAll({json.dumps(CLOSED_WITH_CHILDREN)})).filter((b) => !b.closest('ul[hidden]')).length"


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("page", type=Path)
    parser.add_argument("out", type=Path)
    parser.add_argument("--width", type=int, default=1400)
    parser.add_argument("--height", type=int, default=1000)
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    chrome = DevTools(args.width, args.height)
    try:
        chrome.call("Page.enable")
        chrome.call("Page.navigate", url=args.page.resolve().as_uri())
        chrome.wait_for("Page.loadEventFired")
        title = chrome.evaluate("document.title")
        figures = chrome.evaluate("document.querySelectorAll('figure svg').length")
        chrome.screenshot(args.out / "report.png")
        print(f"{args.page}: \"{title}\", {figures} figures -> {args.out / 'report.png'}")
        if not chrome.evaluate("!!document.getElementById('tree-viewer')"):
            sys.exit(f"{args.page}: no tree viewer on the page (run with search.dump_trees = \"first\" or \"all\")")
        trees = chrome.evaluate("document.querySelectorAll('#tree-pick option').length")
        # The largest tree, chosen in the page's own list.
        chosen = chrome.evaluate("""(() => {
            const pick = document.getElementById('tree-pick');
            const nodes = (o) => Number(o.textContent.match(/(\\d+) nodes/)[1]);
            const largest = Array.from(pick.options).reduce((a, b) => (nodes(b) > nodes(a) ? b : a));
            pick.value = largest.value;
            pick.dispatchEvent(new Event('change'));
            return largest.textContent;
        })()""")
        before = (chrome.evaluate(OPEN), chrome.evaluate(SHOWN))
        chrome.screenshot(args.out / "trees-closed.png", "#tree-viewer")
        # The first closed node that has children; in a tree whose paths already
        # show every node, the first open one's -, so the click closes it.
        opening = chrome.evaluate(CLOSED_COUNT) > 0
        toggle = CLOSED_WITH_CHILDREN if opening else "#tree-view li[data-open='1']:not([data-node='0']) > .tree-node > .tree-toggle"
        clicked = chrome.click(toggle)
        after_node = (chrome.evaluate(OPEN), chrome.evaluate(SHOWN))
        can_open_more = chrome.evaluate(CLOSED_COUNT) > 0
        chrome.click("#tree-expand")
        after_level = (chrome.evaluate(OPEN), chrome.evaluate(SHOWN))
        chrome.click("#tree-view > ul > li > .tree-node > .tree-label")
        details = chrome.evaluate("document.getElementById('tree-details').textContent.split('\\n')[0]")
        chrome.screenshot(args.out / "trees-open.png", "#tree-viewer")
        action = "a closed node's + clicked" if opening else "every node shown at load; an open node's - clicked"
        print(f"tree viewer: {trees} trees, showing the largest: {chosen}; {action}: {clicked}")
        print(f"open nodes / nodes shown: {before[0]} / {before[1]} at load, "
              f"{after_node[0]} / {after_node[1]} after the click, "
              f"{after_level[0]} / {after_level[1]} after 'open one level more'")
        print(f"root's details: {details}")
        print(f"-> {args.out / 'trees-closed.png'}, {args.out / 'trees-open.png'}")
        toggled = after_node[1] > before[1] if opening else after_node[1] < before[1]
        expanded = after_level[1] > after_node[1] if can_open_more else after_level[1] == after_node[1]
        if not clicked or not toggled or not expanded or not details.startswith("node #0"):
            sys.exit("a click did not change the page as it should")
    finally:
        chrome.close()


if __name__ == "__main__":
    main()
