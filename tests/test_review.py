"""The review's functional core and web shell without a browser: the decisions file, Algorithm 1
under a teacher's verdicts, the ranking, the pictures and the server's refusals."""

from __future__ import annotations

import io
import json
import signal
import subprocess
import sys
import time

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner
from conftest import make_sets

from demoscrub.cli.main import cli
from demoscrub.data import decisions as decisions_file
from demoscrub.data.decisions import Decisions
from demoscrub.data.demoset import DemoSet
from demoscrub.data.io import read_demoset, write_demoset
from demoscrub.errors import DemoscrubError
from demoscrub.handling import algorithm1, algorithm1_with_verdicts, negative_proportion
from demoscrub.nao.kinematics import forward_kinematics
from demoscrub.nao.limits import JOINT_NAMES
from demoscrub.pipeline import clean, handle_scores
from demoscrub.review.items import rank_items, reasons_from_table, scores_from_table
from demoscrub.review.pictures import Pictures, layout_of, nearest, standardised


def test_decisions_survive_a_round_trip_through_json_and_csv(tmp_path):
    decisions = (
        Decisions("episode")
        .decide("demo_1", "remove", -1.5, "2024-01-01T00:00:00Z")
        .decide('a "quoted", <odd> id', "keep", 0.25, "2024-01-01T00:00:01Z")
    )
    for name in ("d.json", "d.csv"):
        decisions_file.save(decisions, tmp_path / name)
        assert decisions_file.load(tmp_path / name) == decisions


def test_a_new_verdict_replaces_the_old_and_moves_to_the_end():
    decisions = Decisions().decide("a", "remove", -1.0).decide("b", "keep", 1.0)
    decisions = decisions.decide("a", "keep", -1.0)
    assert [(d.id, d.decision) for d in decisions.entries] == [("b", "keep"), ("a", "keep")]
    assert decisions.forget("a").verdicts() == {"b": "keep"}
    earlier = decisions.entries[0]
    assert decisions.decide("b", "remove", 1.0).restore(earlier, "b").verdicts() == {
        "a": "keep", "b": "keep"}


def test_verdicts_from_another_set_or_grouping_are_refused():
    decisions = Decisions().decide("t1", "keep", 0.0)
    keep, remove = decisions.masks(["t0", "t1", "t2"], "demonstration")
    assert keep.tolist() == [False, True, False] and not remove.any()
    with pytest.raises(DemoscrubError, match="name no demonstration.*'t1'"):
        decisions.masks(["t0"], "demonstration")
    with pytest.raises(DemoscrubError, match="judge demonstrations but episodes.*group-by none"):
        decisions.masks(["t1"], "episode")


@pytest.mark.parametrize(
    ("name", "text", "message"),
    [
        ("d.json", "{", "not JSON"),
        ("d.json", '{"format": "other"}', "not a decisions file"),
        ("d.json", json.dumps({"format": decisions_file.FORMAT, "decisions": [
            {"id": "a", "decision": "maybe"}]}), "decision 1: decision 'maybe'"),
        ("d.csv", "id,decision\na,keep\na,remove\n", "'a' is judged twice"),
        ("d.csv", "name,verdict\n", "expected the columns"),
    ],
)
def test_a_damaged_decisions_file_is_refused_in_one_line(tmp_path, name, text, message):
    (tmp_path / name).write_text(text)
    with pytest.raises(DemoscrubError, match=message):
        decisions_file.load(tmp_path / name)


WRITER = """
import sys
from demoscrub.data import decisions as f
decisions = f.Decisions()
for i in range(100000):
    decisions = decisions.decide(f"demo{i}", "remove", -float(i))
    f.save(decisions, sys.argv[1])
"""


def test_a_writer_killed_at_any_moment_leaves_a_whole_decisions_file(tmp_path):
    path = tmp_path / "decisions.json"
    counts = []
    for delay in (0.0, 0.05, 0.3):
        path.unlink(missing_ok=True)
        writer = subprocess.Popen([sys.executable, "-c", WRITER, str(path)])
        deadline = time.monotonic() + 60
        while not path.exists() and time.monotonic() < deadline:
            time.sleep(0.001)
        time.sleep(delay)
        writer.send_signal(signal.SIGKILL)
        writer.wait()
        entries = decisions_file.load(path).entries
        # Whole: every verdict up to the last one saved, in order.
        assert [d.id for d in entries] == [f"demo{i}" for i in range(len(entries))]
        counts.append(len(entries))
    assert min(counts) > 0


def test_without_verdicts_algorithm1_is_unchanged():
    rng = np.random.default_rng(0)
    influence = rng.normal(size=200)
    none = np.zeros(200, bool)
    plain, judged = algorithm1(influence, 0.1), algorithm1_with_verdicts(influence, 0.1, none, none)
    assert judged.removed.tolist() == plain.removed.tolist()
    assert judged.r_after == pytest.approx(plain.r_after)


def test_verdicts_override_algorithm1_and_the_rest_follows_it():
    influence = np.array([-5.0, -3.0, -2.0, -1.0, 2.0, 4.0, 6.0])
    keep = np.array([1, 0, 0, 0, 0, 0, 0], bool)
    remove = np.array([0, 0, 0, 0, 0, 0, 1], bool)
    h = algorithm1_with_verdicts(influence, 0.4, keep, remove)
    # Item 6 goes first; then r = 11/17, and removing -3, -2, -1 gives 8/14, 6/12, 5/11: the
    # kept -5 holds r above alpha once no unjudged negative is left.
    assert h.removed.tolist() == [6, 1, 2, 3]
    assert h.r_after == pytest.approx(5 / 11)
    assert h.r_before == pytest.approx(negative_proportion(influence))
    assert 0 not in h.removed


def test_a_kept_negative_is_never_removed_and_a_removed_positive_always_is():
    rng = np.random.default_rng(1)
    influence = rng.normal(size=50)
    keep, remove = influence < -1.0, influence > 1.5
    h = algorithm1_with_verdicts(influence, 0.05, keep, remove)
    assert not set(np.flatnonzero(keep)) & set(h.removed.tolist())
    assert set(np.flatnonzero(remove)) <= set(h.removed.tolist())
    with pytest.raises(ValueError, match="both kept and removed"):
        algorithm1_with_verdicts(influence, 0.1, keep, keep)


def test_clean_with_verdicts_by_episode_removes_whole_judged_episodes():
    train, ref, _ = make_sets(n_train=100, n_ref=40, seed=4)
    scores = np.random.default_rng(2).normal(size=100)
    handling, _, labels, _ = handle_scores(train, scores, group_by="episode")
    proposed = [str(labels[g]) for g in handling.removed]
    spared = [str(v) for v in labels if str(v) not in proposed][0]
    decisions = Decisions("episode").decide(proposed[0], "keep", 0).decide(spared, "remove", 0)
    _, kept_rows, _, _ = handle_scores(
        train, scores, group_by="episode", decisions=decisions
    )
    episodes = train.episodes.astype(str)
    assert kept_rows[episodes == proposed[0]].all()
    assert not kept_rows[episodes == spared].any()


def test_rank_puts_the_most_negative_first_and_marks_algorithm1s_removals():
    train, _, _ = make_sets(n_train=60, seed=5)
    scores = np.array([0.5, -2.0, -2.0, 1.0] * 15)
    review = rank_items(train, scores, alpha=0.1)
    assert [i.key for i in review.items[:3]] == ["t1", "t2", "t5"]  # ties in data order
    assert [i.score for i in review.items] == sorted(scores)
    removed = set(algorithm1(scores, 0.1).removed.tolist())
    assert {int(i.rows[0]) for i in review.items if i.proposed} == removed
    assert review.r_before == pytest.approx(negative_proportion(scores))


def test_rank_by_episode_sums_the_frames():
    train, _, _ = make_sets(n_train=50, seed=6)
    scores = np.arange(50, dtype=float) - 40.0
    review = rank_items(train, scores, group_by="episode")
    first = review.items[0]
    assert first.key == "0" and first.rows.tolist() == [0, 1, 2, 3, 4]
    assert first.score == pytest.approx(scores[:5].sum())
    assert review.unit == "episode"
    assert review.flagged_rows.tolist() == (scores < 0).tolist()


def test_each_item_says_why_auto_removes_it_an_episode_each_reason_once():
    train, _, _ = make_sets(n_train=50, seed=6)
    scores = np.arange(50, dtype=float) - 40.0
    reasons = np.full(50, "", dtype=object)
    reasons[[0, 2]] = "round 1: cv-residual at alpha 0.05"
    reasons[[1, 7]] = "round 2: jitter at alpha 0.1"
    rows = {i.key: i.why for i in rank_items(train, scores, reasons=reasons).items}
    assert rows["t0"] == reasons[0] and rows["t7"] == reasons[7] and rows["t3"] == ""
    episodes = {i.key: i.why for i in
                rank_items(train, scores, group_by="episode", reasons=reasons).items}
    assert episodes["0"] == f"{reasons[0]}; {reasons[1]}"
    assert episodes["1"] == reasons[7] and episodes["2"] == ""
    assert all(i.why == "" for i in rank_items(train, scores).items)
    # A table written by influence: empty cells read back as kept rows, no column as no reasons.
    written = pd.read_csv(io.StringIO(
        "row,score,why\n0,-1.0,round 1: paper at alpha 0.1\n1,2.0,\n"))
    assert reasons_from_table(written).tolist() == ["round 1: paper at alpha 0.1", ""]
    assert reasons_from_table(written.drop(columns="why")) is None


def test_scores_from_another_set_are_refused():
    train, _, _ = make_sets(n_train=20, seed=7)
    table = pd.DataFrame({"row": range(20), "id": train.ids, "score": np.linspace(-1, 1, 20)})
    assert scores_from_table(table, train, "s.csv").tolist() == table["score"].tolist()
    with pytest.raises(DemoscrubError, match="row 3 scores id 'x'"):
        scores_from_table(table.assign(id=table["id"].where(table.index != 3, "x")), train, "s")
    with pytest.raises(DemoscrubError, match="19 scores for the 20"):
        scores_from_table(table.iloc[1:], train, "s")
    with pytest.raises(DemoscrubError, match="row 2: score 'nan[?]' is not a finite number"):
        scores_from_table(table.astype({"score": object}).assign(
            score=["nan?" if i == 2 else 0 for i in range(20)]), train, "s")


def test_the_nearest_neighbours_leave_the_demonstration_out():
    states = np.array([[0.0], [1.0], [1.1], [5.0], [1.0]])
    assert nearest(standardised(states), 1, 3).tolist() == [4, 2, 0]


def nao_set(n=12):
    rng = np.random.default_rng(8)
    angles = rng.uniform(-0.5, 0.5, size=(n, 8))
    angles[:, 1] = np.abs(angles[:, 1]) + 0.05
    angles[:, 3], angles[:, 5], angles[:, 7] = -0.5, -0.3, 0.5
    points = forward_kinematics(angles)[:, :, 1:]  # y, z of the six arm joints
    order = [0, 3, 1, 4, 2, 5]  # LShoulder, RShoulder, LElbow, RElbow, LWrist, RWrist
    states = (300 - points[:, order]).reshape(n, 12)
    from demoscrub.nao.keypoints import STATE_NAMES

    ids = np.array([f"$x^{i}$" for i in range(n)])  # would be mathtext if drawn as such
    return DemoSet(states, angles, list(STATE_NAMES), [f"action.{j}" for j in JOINT_NAMES],
                   ids=ids, episodes=np.arange(n) // 4)


def test_nao_postures_are_drawn_once_and_then_served_from_the_cache():
    train = nao_set()
    assert layout_of(train) == "nao-imitation"
    review = rank_items(train, np.linspace(-1, 1, len(train)))
    pictures = Pictures(review, train, train.actions + 0.1)
    first = pictures.png(0, "demonstration")
    assert first.startswith(b"\x89PNG")
    started = time.perf_counter()
    assert pictures.png(0, "demonstration") is first
    assert time.perf_counter() - started < 0.01
    assert pictures.png(3, "timeline").startswith(b"\x89PNG")
    with pytest.raises(KeyError):
        pictures.png(len(train), "demonstration")
    with pytest.raises(KeyError):
        pictures.png(0, "../../etc/passwd")


@pytest.fixture
def client(tmp_path):
    from starlette.testclient import TestClient

    from demoscrub.review.app import create_app
    from demoscrub.review.session import DecisionStore, ReviewSession

    train, _, _ = make_sets(n_train=30, seed=9)
    ids = train.ids.astype(object)
    ids[0] = "<img src=x onerror=alert(1)>"
    train.ids = ids
    train.state_names[0] = "<b>state</b>"
    scores = np.linspace(-1, 1, 30)
    review = rank_items(train, scores)
    store = DecisionStore(tmp_path / "decisions.json", review)
    session = ReviewSession(review, train, store, Pictures(review, train, None))

    def make(token=None, host="127.0.0.1"):
        return TestClient(create_app(session, token), base_url=f"http://{host}:8765")

    return make


def test_ids_and_column_names_reach_the_page_escaped(client):
    page = client().get("/").text
    assert "<img src=x" not in page
    assert "&lt;img src=x onerror=alert(1)&gt;" in page
    item = client().get("/api/item/0").json()
    assert item["id"] == "<img src=x onerror=alert(1)>"
    assert item["columns"][0][0] == "<b>state</b>"


def test_the_server_serves_no_path_it_was_not_given(client):
    c = client()
    for path in ("/static/../pyproject.toml", "/static/%2e%2e%2fapp.py", "/static/app.py",
                 "/picture/0/..%2f..%2fetc%2fpasswd", "/picture/99/demonstration.png",
                 "/picture/0/demonstration.svg", "/api/item/30", "/etc/passwd"):
        assert c.get(path).status_code == 404, path
    assert c.get("/static/review.js").status_code == 200


def test_a_loopback_server_refuses_other_hosts_and_changes_from_elsewhere(client):
    assert client(host="attacker.example").get("/").status_code == 400
    c = client()
    assert c.post("/api/decide", data="index=0&decision=remove",
                  headers={"content-type": "application/x-www-form-urlencoded"}
                  ).status_code == 415
    assert c.post("/api/decide", json={"index": 0, "decision": "remove"},
                  headers={"origin": "http://attacker.example"}).status_code == 403
    assert c.post("/api/decide", json={"index": 0, "decision": "maybe"}).status_code == 400
    done = c.post("/api/decide", json={"index": 0, "decision": "remove"}).json()
    assert done == {"index": 0, "decision": "remove", "reviewed": 1, "total": 30}


def test_with_a_token_every_request_must_carry_it(client):
    c = client(token="s3cret", host="192.0.2.1")
    assert c.get("/").status_code == 403
    assert c.get("/picture/0/demonstration.png").status_code == 403
    assert c.get("/?token=wrong").status_code == 403
    opened = c.get("/?token=s3cret")
    assert opened.status_code == 200
    # The cookie set by the first visit carries the token on.
    assert c.get("/api/item/0").status_code == 200
    assert client(token="s3cret", host="192.0.2.1").get(
        "/api/item/0", headers={"x-demoscrub-token": "s3cret"}).status_code == 200


def test_undo_takes_back_the_last_change_and_a_reopened_review_continues(client, tmp_path):
    c = client()
    c.post("/api/decide", json={"index": 2, "decision": "keep"})
    c.post("/api/decide", json={"index": 2, "decision": "remove"})
    assert c.post("/api/undo", json={}).json()["decision"] == "keep"
    assert c.post("/api/undo", json={}).json()["decision"] == ""
    assert c.post("/api/undo", json={}).json()["index"] is None
    c.post("/api/decide", json={"index": 5, "decision": "keep"})
    assert decisions_file.load(tmp_path / "decisions.json").verdicts() == {"t5": "keep"}


def test_clean_decisions_reports_r_with_and_without_the_verdicts(tmp_path):
    train, ref, bad = make_sets(n_train=120, n_ref=60, seed=10)
    write_demoset(train, tmp_path / "train.csv")
    write_demoset(ref, tmp_path / "ref.csv")
    options = ["--policy", "linear", "--detector", "residual", "--alpha", "0.1"]
    first = clean(train, ref, "linear", detector="residual", alpha=0.1, group_by=None)
    proposed = train.ids[first.handling.removed].astype(str)
    decisions = Decisions().decide(proposed[0], "keep", 0).decide("t0", "remove", 0)
    if "t0" in proposed:
        decisions = decisions.forget("t0").decide(
            next(i for i in train.ids.astype(str) if i not in proposed), "remove", 0)
    decisions_file.save(decisions, tmp_path / "d.csv")
    removed_id = [d.id for d in decisions.entries if d.decision == "remove"][0]
    result = CliRunner().invoke(cli, [
        "clean", str(tmp_path / "train.csv"), str(tmp_path / "ref.csv"), *options,
        "--out", str(tmp_path / "improved.csv"), "--decisions", str(tmp_path / "d.csv"), "-q",
    ])
    assert result.exit_code == 0, result.output
    assert "with the teacher's verdicts" in result.output
    assert "1 kept, 1 removed; without them Algorithm 1 would remove" in result.output
    kept = set(read_demoset(tmp_path / "improved.csv").ids.astype(str))
    assert proposed[0] in kept and removed_id not in kept

    decisions_file.save(Decisions().decide("nobody", "keep", 0), tmp_path / "bad.json")
    refused = CliRunner().invoke(cli, [
        "clean", str(tmp_path / "train.csv"), str(tmp_path / "ref.csv"), *options,
        "--out", str(tmp_path / "other.csv"), "--decisions", str(tmp_path / "bad.json"), "-q",
    ])
    assert refused.exit_code == 2
    assert "name no demonstration" in refused.output
    assert not (tmp_path / "other.csv").exists()


def test_review_refuses_to_write_its_decisions_over_an_input(tmp_path):
    train, ref, _ = make_sets(n_train=20, n_ref=10, seed=11)
    write_demoset(train, tmp_path / "train.csv")
    result = CliRunner().invoke(cli, [
        "review", str(tmp_path / "train.csv"), "--scores", str(tmp_path / "train.csv"),
        "--decisions", str(tmp_path / "train.csv"),
    ])
    assert result.exit_code == 2
    assert "would overwrite the input" in result.output
