"""What every browser test shares: Debian's chromium and its flags, the operator token, a console
server on a free loopback port, the login, and small page readers.

``console_server(tmp_path_factory, name)`` starts ``python -m server.cli serve`` with a temporary
data dir (or yields ``ASSENT_CONSOLE_URL``, an already running console, for development);
``open_browser(p)`` launches chromium headless with the flags that let viser's 3D view render on
software WebGL; ``sign_in(pg, url)`` signs a page in through the operator token's login URL.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
CHROMIUM = os.environ.get("ASSENT_CHROMIUM", "/usr/bin/chromium")
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking", "--disable-component-update",
        "--use-gl=swiftshader", "--enable-unsafe-swiftshader"]
#: the operator token of the console under test (the page signs in through the login URL)
TOKEN = os.environ.get("ASSENT_OPERATOR_TOKEN") or "browser-test-operator-token-0123456789"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def get_json(url: str, token: str = TOKEN):
    req = urllib.request.Request(url, headers={"Authorization": f"Bearer {token}"})
    with urllib.request.urlopen(req, timeout=10) as r:
        return json.loads(r.read())


@contextlib.contextmanager
def console_server(tmp_path_factory, name: str = "console-data", env: dict | None = None, prepare=None,
                   args: tuple[str, ...] = ()):
    """The console's URL, served by a child ``assent serve`` until the block ends (its log is
    raised if it dies before answering ``/healthz``). ``prepare(data_dir)``, when given, fills the
    data dir before the console starts (e.g. known sessions for the review page); ``args``: more
    ``assent serve`` options (e.g. ``--sim-controls``)."""
    if not Path(CHROMIUM).exists() and shutil.which("chromium") is None:
        pytest.fail("Debian's chromium is not installed: `make test` installs it (make chromium)")
    url = os.environ.get("ASSENT_CONSOLE_URL")  # an already running console (development)
    if url:
        yield url
        return
    port = free_port()
    data = tmp_path_factory.mktemp(name)
    if prepare is not None:
        prepare(data)
    log = open(data / "server.log", "w")
    proc = subprocess.Popen([sys.executable, "-m", "server.cli", "serve", "--host", "127.0.0.1", "--port", str(port),
                             "--data-dir", str(data), *args], cwd=REPO, stdout=log, stderr=subprocess.STDOUT,
                            env={**os.environ, "ASSENT_OPERATOR_TOKEN": TOKEN, **(env or {})})
    url = f"http://127.0.0.1:{port}"
    try:
        for _ in range(300):
            try:
                if get_json(url + "/healthz")["status"] == "ok":
                    break
            except OSError:
                if proc.poll() is not None:
                    raise AssertionError((data / "server.log").read_text()) from None
                time.sleep(0.1)
        yield url
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()


def open_browser(playwright):
    """Debian's chromium, headless, with software WebGL (swiftshader) for viser's 3D view."""
    return playwright.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)


def sign_in(pg, server: str) -> None:
    """Sign ``pg`` in through the login URL: a session cookie, then the console at ``/`` (the token
    must leave the address bar)."""
    pg.goto(f"{server}/?token={TOKEN}")
    assert pg.url == server + "/", "the token must leave the address bar"


def close_viser_notice(pg) -> None:
    """viser warns that WebGL is software-rendered (swiftshader); dismiss it."""
    for _ in range(20):
        if pg.evaluate("""() => {
            const d = document.getElementById('viser').contentDocument;
            const b = d && d.querySelector('#webgl-software-rendering button');
            if (b) b.click();
            return !!b; }"""):
            pg.wait_for_timeout(800)  # its fade-out
            return
        pg.wait_for_timeout(250)


def banner(pg) -> str:
    return pg.inner_text("#banner-title").lower()


def wait_banner(pg, word: str, timeout: float) -> None:
    """Wait until the page's banner says ``word``; on timeout, fail with what the page says instead."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    try:
        pg.wait_for_function(f"document.querySelector('#banner-title').textContent.toLowerCase().includes('{word}')",
                             timeout=timeout)
    except PlaywrightTimeout:
        raise AssertionError(f"no {word!r} in the banner after {timeout / 1e3:.0f} s: "
                             f"{pg.inner_text('#banner-title')!r} — {pg.inner_text('#banner-detail')!r}; "
                             f"steps: {pg.inner_text('#steps')!r}") from None


def js(pg, expr: str, timeout: float = 20_000) -> None:
    """Wait until ``expr`` holds on the page; on timeout, fail with what the page shows instead."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    try:
        pg.wait_for_function(expr, timeout=timeout, polling=50)
    except PlaywrightTimeout:
        seen = pg.evaluate("""() => ({banner: document.querySelector('#banner-title').textContent,
            detail: document.querySelector('#banner-detail').textContent,
            tool: document.querySelector('[data-testid=tool-state]').textContent,
            message: document.querySelector('#message').textContent,
            halt: S.state && S.state.snapshot && S.state.snapshot.halt, control: S.control})""")
        raise AssertionError(f"not {expr!r} after {timeout / 1e3:.0f} s; the page shows {seen}") from None


def hold_until_moving(pg, key: str = "Space", tries: int = 3) -> None:
    """Press the hold key and wait until the page shows the tool moving. A hold the page itself
    let go of because the machine starved it (its main thread silent for 0.8 s: "page-unresponsive",
    or its heartbeats late) is pressed again, up to ``tries`` times — that figure is ``bench page``'s,
    not this test's; any other halt, or none, fails with what the page shows."""
    moving = "document.querySelector('[data-testid=tool-state]').textContent === 'moving'"
    for k in range(tries):
        pg.keyboard.down(key)
        try:
            js(pg, moving, 30_000)
            return
        except AssertionError:
            halt = pg.evaluate("S.state && S.state.snapshot && S.state.snapshot.halt")
            source = str((halt or {}).get("source", ""))
            starved = halt and (halt.get("cause") == "heartbeat_lost" or source.startswith("page-unresponsive"))
            if not starved or k == tries - 1:
                raise
            pg.keyboard.up(key)
            pg.wait_for_timeout(500)
