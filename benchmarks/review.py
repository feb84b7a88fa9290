"""How fast `demoscrub review` opens, and what the picture cache saves.

    .venv/bin/python benchmarks/review.py [--n 10000] [--repeat 5] [--layout generic|nao]
        [--screenshot PNG]

The set: the generated task of ``demoscrub.experiments.synthetic`` with ``--n`` training
demonstrations (episodes of 5), or with ``--layout nao`` arm angles and the key joints forward
kinematics places them at (episodes of 8); scores drawn from a normal distribution (seed 0): the
page's cost does not depend on where the scores came from. It is served by the review app under
uvicorn in this process, on 127.0.0.1, as ``demoscrub review`` serves it.

1. The page: the server's answer to ``GET /`` (all ``--n`` items rendered by the template), and
   in headless Chromium (Debian's ``chromium``, when installed) the time from navigation until the
   first item's description and both its pictures have arrived: once with no picture drawn yet,
   then ``--repeat`` times with them cached. Target: under 2 s.
2. The pictures: drawing the first 20 items' pictures (uncached) against serving them again
   (cached), for the generic layout and for the Nao imitation layout (performer, recorded and
   predicted postures).

``--screenshot PNG`` also writes a screenshot of the page with three verdicts given (the one in
docs/review.md: ``.venv/bin/python benchmarks/review.py --n 200 --layout nao --screenshot
docs/images/review.png``).
"""

from __future__ import annotations

import argparse
import os
import shutil
import socket
import statistics
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np

from demoscrub.data.demoset import DemoSet
from demoscrub.experiments.synthetic import synthetic_sets
from demoscrub.nao.keypoints import STATE_NAMES
from demoscrub.nao.kinematics import forward_kinematics
from demoscrub.nao.limits import JOINT_NAMES
from demoscrub.review.app import create_app
from demoscrub.review.items import rank_items
from demoscrub.review.pictures import Pictures
from demoscrub.review.session import DecisionStore, ReviewSession

CHROMIUM = shutil.which("chromium")


def generic_set(n: int) -> tuple[DemoSet, np.ndarray]:
    train, _, _ = synthetic_sets(n_train=n, n_ref=10, seed=0)
    return train, np.random.default_rng(0).normal(size=n)


def nao_set(n: int) -> tuple[DemoSet, np.ndarray]:
    """Arm angles and the key joints forward kinematics puts them at, seen from the front."""
    rng = np.random.default_rng(0)
    angles = rng.uniform(-0.6, 0.6, size=(n, 8))
    angles[:, 1], angles[:, 5] = np.abs(angles[:, 1]) + 0.1, -np.abs(angles[:, 5]) - 0.1
    angles[:, 3], angles[:, 7] = -np.abs(angles[:, 3]) - 0.1, np.abs(angles[:, 7]) + 0.1
    points = forward_kinematics(angles)[:, [0, 3, 1, 4, 2, 5], 1:]
    states = (300.0 - points).reshape(n, 12)
    train = DemoSet(states, angles, list(STATE_NAMES), [f"action.{j}" for j in JOINT_NAMES],
                    ids=np.array([f"d{i}" for i in range(n)]), episodes=np.arange(n) // 8)
    return train, rng.normal(size=n)


def session_for(train: DemoSet, scores: np.ndarray, folder: Path) -> ReviewSession:
    review = rank_items(train, scores, alpha=0.1, detector="normal(0, 1) scores")
    store = DecisionStore(folder / "decisions.json", review)
    predicted = train.actions + 0.05
    return ReviewSession(review, train, store, Pictures(review, train, predicted),
                         {"train": "synthetic", "reference": ""})


def serve(session: ReviewSession) -> tuple[str, object]:
    import uvicorn

    sock = socket.socket()
    sock.bind(("127.0.0.1", 0))
    sock.listen(128)
    config = uvicorn.Config(create_app(session), log_level="warning", lifespan="off")
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, kwargs={"sockets": [sock]}, daemon=True)
    thread.start()
    while not server.started:
        time.sleep(0.01)
    return f"http://127.0.0.1:{sock.getsockname()[1]}/", server


def timed(function, repeat: int) -> list[float]:
    times = []
    for _ in range(repeat):
        started = time.perf_counter()
        function()
        times.append(time.perf_counter() - started)
    return times


def page_times(url: str, repeat: int, screenshot: str | None):
    from playwright.sync_api import sync_playwright

    ready = ("document.body.dataset.ready === '1' && document.images.length === 2 && "
             "Array.from(document.images).every(i => i.complete && i.naturalWidth > 0)")
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        context = browser.new_context(viewport={"width": 1280, "height": 860}, bypass_csp=True)
        page = context.new_page()
        times = []
        for _ in range(repeat + 1):
            started = time.perf_counter()
            page.goto(url)
            page.wait_for_function(ready, polling=5)
            times.append(time.perf_counter() - started)
        if screenshot:
            for key in ("x", "x", "a"):
                page.keyboard.press(key)
            page.wait_for_function("document.body.dataset.saving === '0'")
            page.wait_for_function(ready, polling=5)
            page.screenshot(path=screenshot)
        browser.close()
    return times[0], times[1:]


def picture_times(session: ReviewSession, count: int = 20) -> tuple[float, float]:
    kinds = [(i, k) for i in range(count) for k in session.pictures.kinds(i)]
    cold = timed(lambda: [session.pictures.png(i, k) for i, k in kinds], 1)[0] / len(kinds)
    warm = timed(lambda: [session.pictures.png(i, k) for i, k in kinds], 5)
    return cold, min(warm) / len(kinds)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=10_000)
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--layout", choices=("generic", "nao"), default="generic")
    parser.add_argument("--screenshot", default=None)
    args = parser.parse_args()
    print(f"load average {os.getloadavg()[0]:.1f}; {os.cpu_count()} CPU cores")
    with tempfile.TemporaryDirectory() as folder:
        train, scores = (generic_set if args.layout == "generic" else nao_set)(args.n)
        started = time.perf_counter()
        session = session_for(train, scores, Path(folder))
        print(f"ranking {args.n} demonstrations: {time.perf_counter() - started:.3f} s")
        url, server = serve(session)
        html = timed(lambda: urllib.request.urlopen(url).read(), args.repeat)
        size = len(urllib.request.urlopen(url).read())
        print(f"GET / ({size / 1e6:.2f} MB of HTML): median {statistics.median(html):.3f} s")
        if CHROMIUM:
            first, again = page_times(url, args.repeat, args.screenshot)
            print(f"page open in chromium, pictures not yet drawn: {first:.3f} s")
            print(f"page open in chromium, pictures cached: median "
                  f"{statistics.median(again):.3f} s (of {len(again)})")
        else:
            print("chromium not installed: the page was not opened in a browser")
        server.should_exit = True
        for name, (data, values) in (("generic", generic_set(2000)), ("nao", nao_set(2000))):
            with tempfile.TemporaryDirectory() as other:
                cold, warm = picture_times(session_for(data, values, Path(other)))
            print(f"{name} pictures: drawn {cold * 1e3:.1f} ms, cached {warm * 1e6:.1f} us "
                  f"({cold / warm:.0f}x)")


if __name__ == "__main__":
    main()
