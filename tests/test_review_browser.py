"""``demoscrub review`` in a real browser: headless Chromium (Debian's ``chromium``) driven by
Playwright, against the command run as a user runs it. Nothing is downloaded: Playwright is told
where Chromium is, and the tests say why they skip when it is not there."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request

import numpy as np
import pytest
from click.testing import CliRunner
from conftest import make_sets

from demoscrub.cli.main import cli
from demoscrub.data import decisions as decisions_file
from demoscrub.data.io import read_demoset, write_demoset
from demoscrub.pipeline import clean

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
playwright_api = pytest.importorskip(
    "playwright.sync_api", reason="playwright is not installed (make install installs it)"
)
pytestmark = pytest.mark.skipif(
    not os.access(CHROMIUM, os.X_OK),
    reason="chromium is not installed (make install runs apt-get install chromium)",
)

#: The id of the most negative demonstration: markup that must reach the page as text.
SCRIPT_ID = "<script>window.pwned = 1</script>"
OPTIONS = ["--policy", "linear", "--detector", "residual", "--alpha", "0.1"]
#: Waits in the page for every picture to have arrived and been decoded.
PICTURES_LOADED = (
    "document.images.length > 0 && "
    "Array.from(document.images).every(i => i.complete && i.naturalWidth > 0)"
)
SAVED = "document.body.dataset.saving === '0'"


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    """A small generated set whose most negative demonstration's id is a script tag."""
    folder = tmp_path_factory.mktemp("review")
    train, ref, _ = make_sets(n_train=120, n_ref=60, bad_frac=0.1, seed=3)
    scores = clean(train, ref, "linear", detector="residual", alpha=0.1, group_by=None)
    ids = train.ids.astype(object)
    ids[int(np.argmin(scores.scores.score))] = SCRIPT_ID
    train.ids = ids
    write_demoset(train, folder / "train.csv")
    write_demoset(ref, folder / "ref.csv")
    return folder


class Server:
    """``demoscrub review`` in its own process, and the address it printed."""

    def __init__(self, folder, decisions, *extra):
        self.process = subprocess.Popen(
            [sys.executable, "-m", "demoscrub", "review", str(folder / "train.csv"),
             str(folder / "ref.csv"), *OPTIONS, "--port", "0", "-q",
             "--decisions", str(decisions), *extra],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            env={**os.environ, "OMP_NUM_THREADS": "1"},
        )
        self.output = []
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            line = self.process.stdout.readline()
            if not line:
                break
            self.output.append(line)
            match = re.search(r"review at (\S+)", line)
            if match:
                self.url = match.group(1)
                break
        if not hasattr(self, "url"):
            self.stop()
            pytest.fail("the server did not start:\n" + "".join(self.output))
        token = re.search(r"\?token=(\S+)", self.url)
        self.token = token.group(1) if token else None
        self.root = self.url.split("?")[0]

    def kill(self) -> None:
        self.process.send_signal(signal.SIGKILL)
        self.process.wait(timeout=30)

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.kill()


@pytest.fixture
def start(data):
    servers = []

    def starting(decisions, *extra) -> Server:
        servers.append(Server(data, decisions, *extra))
        return servers[-1]

    yield starting
    for server in servers:
        server.stop()


@pytest.fixture(scope="module")
def browser():
    with playwright_api.sync_playwright() as p:
        # --no-sandbox: Chromium's sandbox needs user namespaces that containers often lack.
        launched = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        yield launched
        launched.close()


@pytest.fixture
def page(browser):
    # The page's Content-Security-Policy forbids eval, which Playwright's waits use.
    context = browser.new_context(viewport={"width": 1280, "height": 900}, bypass_csp=True)
    opened = context.new_page()
    opened.errors = []
    opened.on("pageerror", lambda error: opened.errors.append(str(error)))
    yield opened
    context.close()


def open_review(page, url):
    page.goto(url)
    page.wait_for_selector("body[data-ready='1']")
    page.wait_for_function(PICTURES_LOADED)


def verdicts_on_page(page) -> dict[str, str]:
    return page.eval_on_selector_all(
        "#items li",
        "els => Object.fromEntries(els.filter(e => e.dataset.d).map("
        "e => [e.textContent, e.dataset.d]))",
    )


def test_the_most_negative_demonstration_is_first_and_its_picture_loads(start, page, tmp_path):
    server = start(tmp_path / "decisions.json")
    open_review(page, server.url)
    keys = page.locator("#items li").all_text_contents()
    scores = [float(li.get_attribute("data-score")) for li in page.locator("#items li").all()]
    assert keys[0] == SCRIPT_ID
    assert scores == sorted(scores)
    assert page.locator("#items li").count() == 120
    assert page.locator("#items li.current").text_content() == SCRIPT_ID
    kinds = [img.get_attribute("data-kind") for img in page.locator("#pictures img").all()]
    assert kinds == ["demonstration", "timeline"]
    assert page.evaluate("document.images[0].naturalWidth") > 100
    assert page.text_content("#progress").split() == ["0", "of", "120", "reviewed"]


def test_with_auto_the_detail_says_why_its_choice_removes_the_demonstration(start, page,
                                                                          tmp_path):
    server = start(tmp_path / "decisions.json", "--detector", "auto")
    open_review(page, server.url)
    facts = page.text_content("#detail-facts")
    assert "why: round 1: " in facts and " at alpha " in facts
    assert not page.errors


def test_an_id_holding_a_script_tag_is_shown_as_text(start, page, tmp_path):
    server = start(tmp_path / "decisions.json")
    open_review(page, server.url)
    assert page.text_content("#detail-id") == SCRIPT_ID
    assert page.evaluate("window.pwned") is None
    assert page.locator("#items script, #detail script").count() == 0
    assert page.errors == []


def test_keys_remove_two_keep_one_and_a_reload_shows_the_three(start, page, tmp_path):
    path = tmp_path / "decisions.json"
    server = start(path)
    open_review(page, server.url)
    keys = page.locator("#items li").all_text_contents()
    for key in ("x", "x", "a"):
        page.keyboard.press(key)
    page.wait_for_function(SAVED)
    expected = {keys[0]: "remove", keys[1]: "remove", keys[2]: "keep"}
    assert decisions_file.load(path).verdicts() == expected
    assert page.text_content("#reviewed") == "3"

    page.reload()
    page.wait_for_selector("body[data-ready='1']")
    assert verdicts_on_page(page) == expected
    assert page.text_content("#reviewed") == "3"
    # The review continues at the first pending item.
    assert page.locator("#items li.current").text_content() == keys[3]


def test_undo_filters_and_the_mouse(start, page, tmp_path):
    path = tmp_path / "decisions.json"
    server = start(path)
    open_review(page, server.url)
    keys = page.locator("#items li").all_text_contents()
    page.keyboard.press("x")
    page.keyboard.press("u")
    page.wait_for_function(SAVED)
    assert decisions_file.load(path).verdicts() == {}
    page.locator("#items li").nth(4).click()
    page.click("#keep")
    page.keyboard.press("j")
    page.keyboard.press("x")
    page.wait_for_function(SAVED)
    assert decisions_file.load(path).verdicts() == {keys[4]: "keep", keys[6]: "remove"}
    page.click("#filters button[data-filter='keep']")
    assert page.locator("#items li:visible").all_text_contents() == [keys[4]]
    page.click("#filters button[data-filter='pending']")
    assert page.locator("#items li:visible").count() == 118


def test_a_killed_server_leaves_the_decisions_file_intact_and_a_restart_continues(
    start, page, tmp_path
):
    path = tmp_path / "decisions.csv"
    server = start(path)
    open_review(page, server.url)
    keys = page.locator("#items li").all_text_contents()
    for key in ("x", "a", "x"):
        page.keyboard.press(key)
    page.wait_for_function(SAVED)
    page.keyboard.press("x")  # the server is killed while this one may be on its way
    server.kill()
    judged = decisions_file.load(path).verdicts()
    assert {keys[0]: "remove", keys[1]: "keep", keys[2]: "remove"}.items() <= judged.items()
    assert len(judged) in (3, 4)

    again = start(path)
    open_review(page, again.url)
    assert verdicts_on_page(page) == judged
    assert page.text_content("#reviewed") == str(len(judged))


def test_clean_honours_the_teachers_verdicts(start, page, data, tmp_path):
    path = tmp_path / "decisions.json"
    server = start(path)
    open_review(page, server.url)
    keys = page.locator("#items li").all_text_contents()
    # Keep the most negative, remove two that Algorithm 1 would keep.
    page.keyboard.press("a")
    page.locator("#items li").nth(len(keys) - 1).click()
    page.keyboard.press("x")
    page.locator("#items li").nth(len(keys) - 2).click()
    page.keyboard.press("x")
    page.wait_for_function(SAVED)
    server.stop()

    result = CliRunner().invoke(cli, [
        "clean", str(data / "train.csv"), str(data / "ref.csv"), *OPTIONS,
        "--out", str(tmp_path / "improved.csv"), "--decisions", str(path), "-q", "--json",
    ])
    assert result.exit_code == 0, result.output
    kept = set(read_demoset(tmp_path / "improved.csv").ids.astype(str))
    assert keys[0] in kept
    assert keys[-1] not in kept and keys[-2] not in kept
    summary = json.loads(result.stdout)
    assert summary["verdicts"]["kept"] == 1 and summary["verdicts"]["removed"] == 2
    # Keeping the most negative leaves more for Algorithm 1 to remove (and r may stay above
    # alpha once no unjudged negative is left).
    alone = summary["verdicts"]["without_verdicts"]
    assert alone["r_after"] <= 0.1 < summary["r_after"]
    assert summary["n_removed_demonstrations"] >= alone["n_removed_demonstrations"] + 1


def get(url, **headers):
    request = urllib.request.Request(url, headers=headers)
    try:
        with urllib.request.urlopen(request, timeout=30) as response:
            return response.status, response.read()
    except urllib.error.HTTPError as error:
        return error.code, error.read()


def test_a_bind_beyond_loopback_refuses_requests_without_the_token(start, page, tmp_path):
    server = start(tmp_path / "decisions.json", "--host", "0.0.0.0")
    assert server.token and f"?token={server.token}" in server.url
    local = server.root.replace("0.0.0.0", "127.0.0.1")
    for path in ("", "api/item/0", "picture/0/demonstration.png", "static/review.js"):
        status, body = get(local + path)
        assert status == 403, path
        assert b"token" in body
    assert get(local + "?token=wrong")[0] == 403
    assert get(local + "api/item/0", **{"X-Demoscrub-Token": server.token})[0] == 200
    # The page opened with the token keeps working: its pictures and saves carry the cookie.
    open_review(page, local + f"?token={server.token}")
    page.keyboard.press("x")
    page.wait_for_function(SAVED)
    assert page.text_content("#reviewed") == "1"
