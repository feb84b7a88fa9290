"""Every command the documentation shows runs as shown.

Each ``demoscrub ...`` line of a fenced block in README.md and docs/*.md (``\\`` continuations
joined) is run through the command line, in the order of its document, in a folder per document
that holds small data sets under the names the documents use (``fixtures_datasets``); every
```python block is executed there too. A command passes when it exits with status 0 and writes
the files it names. ``demoscrub sim-nao`` serves until Ctrl-C, as in the documents' "terminal 1":
it runs in its own process for the rest of its document (on a free port instead of the fixed
9559, which another process may hold) and must exit 0 on SIGINT at the end.
"""

from __future__ import annotations

import contextlib
import importlib.util
import os
import shlex
import signal
import socket
import subprocess
import sys
import threading
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import fixtures_datasets as fixtures
import pytest
from click.testing import CliRunner

from demoscrub.cli.main import cli
from demoscrub.data.demoset import DemoSet
from demoscrub.data.io import write_demoset

ROOT = Path(__file__).resolve().parents[1]
DOCUMENTS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]

#: Commands not run, with the reason; each must still appear in the documents.
NOT_RUN = {
    "demoscrub record webcam:0 --robot tcp://nao.local:9559 --out demos.csv --min-confidence 0.3":
        "needs a camera and a Nao robot on the network",
}

#: Commands that fail because of a bug in the command line (not in the documents), with the bug.
CLI_BUGS: dict[str, str] = {}

#: Options whose value is a file or folder the command must have written.
OUTPUT_OPTIONS = ("--out", "--removed", "--episodes-csv", "--figure", "--render", "--out-dataset")

#: Modules of demoscrub's extras (and of the photo fixture) a snippet needs when it names the key.
EXTRAS = {
    "photo.jpg": ("mediapipe", "cv2", "skimage"),
    "sim-nao": ("qi",),
    "tcp://": ("qi",),
    "demoscrub.robot.bridge": ("qi",),
    "webcam:": ("cv2",),
}

#: What ``demoscrub sim-nao`` prints on stderr once it serves.
SERVING = "serving ALMotion at tcp://"


@dataclass(frozen=True)
class Snippet:
    """A command or a Python block of a document, at the line where it starts."""

    document: str
    line: int
    kind: str  # "command" or "python"
    text: str

    def __str__(self) -> str:
        return f"{self.document}:{self.line}"


def fenced_blocks(text: str) -> Iterator[tuple[str, int, list[str]]]:
    """(info string, line number of the first content line, content lines) of each block."""
    info, start, lines = None, 0, []
    for number, line in enumerate(text.splitlines(), start=1):
        if line.startswith("```"):
            if info is None:
                info, start, lines = line[3:].strip(), number + 1, []
            else:
                yield info, start, lines
                info = None
        elif info is not None:
            lines.append(line)


def commands(lines: list[str], start: int) -> Iterator[tuple[int, str]]:
    """(line number, command) of each ``demoscrub`` line, continuation lines joined."""
    joined: list[str] = []
    first = start
    for number, line in enumerate(lines, start=start):
        if not joined:
            first = number
        if line.endswith("\\"):
            joined.append(line[:-1])
            continue
        logical = " ".join(part.strip() for part in [*joined, line])
        joined = []
        if logical.startswith("demoscrub "):
            yield first, logical


def snippets(path: Path) -> list[Snippet]:
    name = str(path.relative_to(ROOT))
    found = []
    for info, start, lines in fenced_blocks(path.read_text()):
        if info == "python":
            found.append(Snippet(name, start, "python", "\n".join(lines)))
        else:
            found += [Snippet(name, n, "command", c) for n, c in commands(lines, start)]
    return found


SNIPPETS = [s for document in DOCUMENTS for s in snippets(document)]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def inside(folder: Path) -> Iterator[None]:
    """Work in ``folder``, with it as the home folder too (documents write ``~/.minari``)."""
    before, home = Path.cwd(), os.environ.get("HOME")
    os.chdir(folder)
    os.environ["HOME"] = str(folder)
    try:
        yield
    finally:
        os.chdir(before)
        if home is None:
            del os.environ["HOME"]
        else:
            os.environ["HOME"] = home


def prepare(folder: Path) -> Path:
    """The files the documents start from, under the names they use."""
    train, reference, _ = fixtures.write_tables(folder)
    # A reference table for a Minari set carries the names the Minari reader gives its columns.
    write_demoset(
        DemoSet(
            reference.states, reference.actions,
            [f"state[{i}]" for i in range(reference.state_dim)],
            [f"action[{i}]" for i in range(reference.action_dim)],
        ),
        folder / "minari_ref.csv",
    )
    fixtures.write_robomimic(folder / "low_dim.hdf5")
    # 206 episodes, as PushT has; one training episode in ten (2, 12, ...) careless.
    pusht, _, _, _ = fixtures.task_sets(n_train=1030, bad_frac=0.0)
    careless = fixtures.with_misleading_episodes(pusht, range(2, 180, 10))
    fixtures.write_lerobot_v30(folder / "pusht", careless)
    fixtures.write_minari(folder / ".minari" / "datasets" / "cartpole" / "random-v0", train)
    keypoints = fixtures.write_openpose_frames(folder / "keypoints")
    fixtures.write_angles(folder / "angles.csv", keypoints)
    if importlib.util.find_spec("skimage") and importlib.util.find_spec("cv2"):
        fixtures.write_photo(folder / "photo.jpg")
    return folder


@dataclass
class Server:
    """A ``demoscrub sim-nao`` serving in its own process, its stderr collected."""

    process: subprocess.Popen
    lines: list[str] = field(default_factory=list)
    ready: threading.Event = field(default_factory=threading.Event)

    def collect(self) -> None:
        for line in self.process.stderr:
            self.lines.append(line)
            if SERVING in line:
                self.ready.set()
        self.ready.set()

    def stop(self) -> str | None:
        """Ctrl-C; a description of what went wrong, or None."""
        if self.process.poll() is None:
            self.process.send_signal(signal.SIGINT)
        try:
            status = self.process.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.process.kill()
            return "did not stop within 30 s of Ctrl-C"
        if status != 0:
            return f"exit status {status} after Ctrl-C:\n{''.join(self.lines)}"
        return None


class Session:
    """One document's commands and blocks, run in order in that document's folder."""

    def __init__(self, folder: Path, steps: list[Snippet]) -> None:
        self.folder = prepare(folder)
        self.steps = steps
        self.outcomes: dict[Snippet, str | None] = {}
        self.ports: dict[str, str] = {}
        self.servers: list[Server] = []

    def outcome(self, snippet: Snippet) -> str | None:
        """Run the steps up to ``snippet``; what went wrong with it, or None."""
        for step in self.steps[: self.steps.index(snippet) + 1]:
            if step not in self.outcomes:
                skipped = step.text in NOT_RUN or missing_extras(step)
                with inside(self.folder):
                    self.outcomes[step] = None if skipped else self.run(step)
        return self.outcomes[snippet]

    def run(self, step: Snippet) -> str | None:
        if step.kind == "python":
            try:
                exec(compile(step.text, str(step), "exec"), {"__name__": "__main__"})
            except Exception:
                return traceback.format_exc()
            return None
        argv = [self.ports.get(a, a) for a in shlex.split(step.text, comments=True)]
        argv = [os.path.expanduser(a) for a in argv]  # as the shell expands ~
        if argv[1] == "sim-nao":
            return self.serve(argv)
        result = CliRunner().invoke(cli, argv[1:])
        if result.exit_code != 0:
            error = result.exception
            trace = "".join(traceback.format_exception(error))
            trace = "" if isinstance(error, SystemExit) else trace
            return f"exit status {result.exit_code}:\n{result.output}\n{trace}"
        missing = [
            argv[i + 1]
            for i, a in enumerate(argv[:-1])
            if a in OUTPUT_OPTIONS and not Path(argv[i + 1]).exists()
        ]
        return f"exit status 0 but did not write {', '.join(missing)}" if missing else None

    def serve(self, argv: list[str]) -> str | None:
        if "--port" in argv:
            at = argv.index("--port") + 1
            if argv[at] != "0":
                port = str(free_port())
                self.ports[f"tcp://127.0.0.1:{argv[at]}"] = f"tcp://127.0.0.1:{port}"
                argv[at] = port
        process = subprocess.Popen(
            [sys.executable, "-m", "demoscrub", *argv[1:]],
            cwd=self.folder,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        server = Server(process)
        self.servers.append(server)
        threading.Thread(target=server.collect, daemon=True).start()
        if not server.ready.wait(timeout=120) or process.poll() is not None:
            return f"not serving:\n{''.join(server.lines)}"
        return None

    def close(self) -> list[str]:
        return [problem for server in self.servers if (problem := server.stop())]


def missing_extras(step: Snippet) -> list[str]:
    needed = {m for key, modules in EXTRAS.items() if key in step.text for m in modules}
    return sorted(m for m in needed if importlib.util.find_spec(m) is None)


@pytest.fixture(scope="module")
def sessions(tmp_path_factory) -> Iterator[Callable[[str], Session]]:
    opened: dict[str, Session] = {}

    def session(document: str) -> Session:
        if document not in opened:
            steps = [s for s in SNIPPETS if s.document == document]
            folder = tmp_path_factory.mktemp(Path(document).stem)
            opened[document] = Session(folder, steps)
        return opened[document]

    yield session
    problems = [f"sim-nao of {d}: {p}" for d, s in opened.items() for p in s.close()]
    assert not problems, "\n".join(problems)


def cases() -> list:
    params = []
    for snippet in SNIPPETS:
        marks = []
        if snippet.text in NOT_RUN:
            marks.append(pytest.mark.skip(reason=NOT_RUN[snippet.text]))
        if snippet.text in CLI_BUGS:
            marks.append(pytest.mark.xfail(strict=True, reason=CLI_BUGS[snippet.text]))
        params.append(pytest.param(snippet, id=str(snippet), marks=marks))
    return params


@pytest.mark.parametrize("snippet", cases())
def test_documented_snippet_runs(sessions, snippet):
    if missing := missing_extras(snippet):
        pytest.skip(f"needs {', '.join(missing)} (an extra of demoscrub)")
    problem = sessions(snippet.document).outcome(snippet)
    assert problem is None, f"{snippet}: {snippet.text}\n{problem}"


def test_every_document_with_commands_is_found_and_the_lists_are_current():
    shown = {s.text for s in SNIPPETS}
    assert {"README.md", "docs/datasets.md", "docs/robot.md"} <= {s.document for s in SNIPPETS}
    assert set(NOT_RUN) <= shown, set(NOT_RUN) - shown
    assert set(CLI_BUGS) <= shown, set(CLI_BUGS) - shown


def test_continuation_lines_are_joined_and_other_lines_ignored():
    lines = ["# a comment", "demoscrub clean a.csv b.csv \\", "    --out c.csv", "make demo"]
    assert list(commands(lines, 10)) == [(11, "demoscrub clean a.csv b.csv --out c.csv")]


def test_a_command_that_fails_or_writes_nothing_is_reported(tmp_path):
    failing = Snippet("x.md", 1, "command", "demoscrub evaluate absent.pt test.csv")
    silent = Snippet("x.md", 2, "command", "demoscrub benchmark nao-imitation --help --out nowhere")
    session = Session(tmp_path, [failing, silent])
    assert session.outcome(failing).startswith("exit status 2")
    assert session.outcome(silent) == "exit status 0 but did not write nowhere"
