"""``demoscrub review --rerun``: the review written as a Rerun recording and read back with
rerun's own reader (``rerun.chunk.RrdReader`` where the release has it, else
``rerun.dataframe``), the refusals of the command line and the missing extra."""

from __future__ import annotations

import re
import sys

import numpy as np
import pandas as pd
import pytest
from click.testing import CliRunner
from conftest import make_sets

from demoscrub.atomic import is_temporary
from demoscrub.cli.main import cli
from demoscrub.data.demoset import DemoSet
from demoscrub.data.io import write_demoset
from demoscrub.errors import DemoscrubError
from demoscrub.nao.keypoints import STATE_NAMES
from demoscrub.nao.kinematics import forward_kinematics
from demoscrub.nao.limits import JOINT_NAMES
from demoscrub.review import rerun as export_module
from demoscrub.review.items import rank_items
from demoscrub.review.rerun import FLAGGED_RGB, LEFT_RGB, export, path_part

# The readers name a component differently by release (0.22: Scalar, Position2D; 0.46:
# scalars, positions); the tests compare under one name.
COMPONENT = {"scalar": "scalars", "position2d": "positions", "color": "colors",
             "linestrip2d": "strips", "labels": "text"}


def read_rrd(path) -> dict[str, dict[str, dict[int, list]]]:
    """entity path -> component -> frame -> the values logged there, read by rerun itself."""
    rr = pytest.importorskip("rerun", reason="rerun-sdk (extra demoscrub[rerun]) not installed")
    found: dict[str, dict[str, dict[int, list]]] = {}

    def keep(entity, name, frames, values):
        component = name.rsplit(":", 1)[-1].lower()
        component = COMPONENT.get(component, component)
        for frame, value in zip(frames, values, strict=True):
            if value is not None:
                found.setdefault(entity, {}).setdefault(component, {})[frame] = value

    try:
        from rerun.chunk import RrdReader
    except ImportError:
        table = rr.dataframe.load_recording(str(path)).view(
            index="frame", contents="/**").select().read_all()
        frames = table.column("frame").to_pylist()
        for name in table.schema.names:
            if name.startswith("/"):
                entity, _, component = name.partition(":")
                keep(entity, component, frames, table.column(name).to_pylist())
        return found
    for chunk in RrdReader(str(path)).stream().to_chunks():
        batch = chunk.to_record_batch()
        if "frame" not in batch.schema.names:
            continue
        frames = batch.column("frame").to_pylist()
        for name in batch.schema.names:
            if ":" in name and not name.startswith("rerun."):
                keep(chunk.entity_path, name, frames, batch.column(name).to_pylist())
    return found


def scalar_series(found, entity) -> dict[int, float]:
    return {frame: value[0] for frame, value in found[entity]["scalars"].items()}


def packed(rgb) -> int:
    """An RGB colour as Rerun stores it (0xRRGGBBAA)."""
    r, g, b = rgb
    return (r << 24) | (g << 16) | (b << 8) | 0xFF


def nao_episodes():
    """Nao imitation demonstrations in three interleaved episodes of 5, 3 and 4 frames."""
    rng = np.random.default_rng(3)
    labels = np.array(["walk 1"] * 5 + ["b"] * 3 + ["c"] * 4)
    labels = labels[rng.permutation(len(labels))]
    n = len(labels)
    angles = rng.uniform(-0.5, 0.5, size=(n, 8))
    angles[:, 1] = np.abs(angles[:, 1]) + 0.05
    points = forward_kinematics(angles)[:, :, 1:]
    states = (300 - points[:, [0, 3, 1, 4, 2, 5]]).reshape(n, 12)
    return DemoSet(states, angles, list(STATE_NAMES), [f"action.{j}" for j in JOINT_NAMES],
                   ids=np.array([f"d{i}" for i in range(n)]), episodes=labels)


def test_a_nao_review_round_trips_episodes_frames_scores_flags_and_joints(tmp_path):
    pytest.importorskip("rerun", reason="rerun-sdk (extra demoscrub[rerun]) not installed")
    train = nao_episodes()
    scores = np.random.default_rng(4).normal(size=len(train))
    review = rank_items(train, scores, alpha=0.1)
    predicted = train.actions + 0.25
    export(train, review, predicted, tmp_path / "review.rrd")
    found = read_rrd(tmp_path / "review.rrd")

    labels = pd.unique(train.episodes)
    assert {e.split("/")[2] for e in found if e.startswith("/episodes/")} == {
        path_part(label) for label in labels}
    assert 0 < review.flagged_rows.sum() < len(train)
    for label in labels:
        rows = np.flatnonzero(train.episodes == label)
        root = f"/episodes/{path_part(label)}"
        score = scalar_series(found, f"{root}/score")
        assert sorted(score) == list(range(len(rows)))
        assert score == pytest.approx(dict(enumerate(scores[rows])))
        flagged = [t for t, v in scalar_series(found, f"{root}/flagged").items() if v == 1]
        expected = np.flatnonzero(review.flagged_rows[rows]).tolist()
        assert sorted(flagged) == expected
        assert sorted(found.get(f"{root}/log", {}).get("text", {})) == expected
        for t in expected:
            assert found[f"{root}/log"]["text"][t] == [
                f"flagged: d{rows[t]} (score {scores[rows[t]]:.4g})"]
        joints = found[f"{root}/key_joints"]
        assert sorted(joints["positions"]) == list(range(len(rows)))
        last = len(rows) - 1
        assert np.asarray(joints["positions"][last]) == pytest.approx(
            train.states[rows[last]].reshape(6, 2), abs=1e-3)
        for t, colours in joints["colors"].items():
            assert colours[0] == packed(FLAGGED_RGB if t in expected else LEFT_RGB)
        assert len(found[f"{root}/key_joints/bones"]["strips"][0]) == 5
        recorded = scalar_series(found, f"{root}/angles/LShoulderPitch/recorded")
        assert recorded == pytest.approx(dict(enumerate(train.actions[rows, 0])))
        guessed = scalar_series(found, f"{root}/angles/RElbowRoll/predicted")
        assert guessed == pytest.approx(dict(enumerate(predicted[rows, 7])))


def test_a_generic_set_logs_states_and_actions_as_scalars(tmp_path):
    pytest.importorskip("rerun", reason="rerun-sdk (extra demoscrub[rerun]) not installed")
    train, _, _ = make_sets(n_train=12, seed=2)
    train.episodes = None
    review = rank_items(train, np.linspace(-1, 1, len(train)))
    export(train, review, None, tmp_path / "generic.rrd")
    found = read_rrd(tmp_path / "generic.rrd")
    root = "/episodes/all"
    assert not any("key_joints" in e or e.endswith("/predicted") for e in found)
    assert scalar_series(found, f"{root}/state/state.2") == pytest.approx(
        dict(enumerate(train.states[:, 2])))
    assert scalar_series(found, f"{root}/action/action.1/recorded") == pytest.approx(
        dict(enumerate(train.actions[:, 1])))
    assert scalar_series(found, f"{root}/score")[11] == pytest.approx(1.0)


def test_a_failed_export_leaves_the_old_file_and_no_temporary_one(tmp_path, monkeypatch):
    pytest.importorskip("rerun", reason="rerun-sdk (extra demoscrub[rerun]) not installed")
    train = nao_episodes()
    review = rank_items(train, np.linspace(-1, 1, len(train)))
    target = tmp_path / "review.rrd"
    target.write_bytes(b"the earlier export")

    def fail(*args):
        raise RuntimeError("killed mid-export")

    monkeypatch.setattr(export_module, "_log_episode", fail)
    with pytest.raises(RuntimeError, match="killed mid-export"):
        export(train, review, None, target)
    assert target.read_bytes() == b"the earlier export"
    assert [p.name for p in tmp_path.iterdir()] == ["review.rrd"]


def scored_files(tmp_path):
    train, _, _ = make_sets(n_train=20, seed=5)
    write_demoset(train, tmp_path / "train.csv")
    scores = np.linspace(-1.0, 0.9, len(train))
    pd.DataFrame({"row": np.arange(len(train)), "id": train.ids, "score": scores}).to_csv(
        tmp_path / "scores.csv", index=False)
    return train, scores


def test_review_rerun_writes_the_file_and_serves_nothing(tmp_path):
    pytest.importorskip("rerun", reason="rerun-sdk (extra demoscrub[rerun]) not installed")
    train, scores = scored_files(tmp_path)
    out = tmp_path / "out" / "review.rrd"
    result = CliRunner().invoke(cli, [
        "review", str(tmp_path / "train.csv"), "--scores", str(tmp_path / "scores.csv"),
        "--group-by", "none", "--policy", "linear", "--decisions", str(tmp_path / "d.json"),
        "--rerun", str(out),
    ])
    assert result.exit_code == 0, result.output
    # Algorithm 1 at alpha 0.1 removes the 8 most negative, rows 0-7: episode 0 and 3 of episode 1.
    assert f"wrote 4 episodes, 8 frames flagged, to {out}" in result.output
    assert "review at" not in result.output and not (tmp_path / "d.json").exists()
    assert not any(is_temporary(p.name) for p in out.parent.iterdir())
    found = read_rrd(out)
    first = scalar_series(found, "/episodes/0/score")
    assert first == pytest.approx(dict(enumerate(scores[:5])))
    assert [t for t, v in scalar_series(found, "/episodes/1/flagged").items() if v] == [0, 1, 2]
    assert sorted(found["/episodes/1/log"]["text"]) == [0, 1, 2]
    assert "/episodes/2/log" not in found
    assert sorted(scalar_series(found, "/episodes/3/action/action.0/predicted")) == list(range(5))


@pytest.mark.parametrize(
    ("target", "message"),
    [("train.csv", "--rerun .*train.csv would overwrite the input TRAIN"),
     ("scores.csv", "would overwrite the input --scores"),
     ("review.txt", "unknown suffix '.txt'; expected one of .rrd")],
)
def test_review_rerun_refuses_an_input_or_a_wrong_suffix_in_one_line(tmp_path, target, message):
    scored_files(tmp_path)
    before = {p.name: p.read_bytes() for p in tmp_path.iterdir()}
    result = CliRunner().invoke(cli, [
        "review", str(tmp_path / "train.csv"), "--scores", str(tmp_path / "scores.csv"),
        "--decisions", str(tmp_path / "d.json"), "--rerun", str(tmp_path / target),
    ])
    assert result.exit_code == 2
    error = [line for line in result.output.splitlines() if line.strip()]
    assert len(error) == 1 and re.search(message, error[0]), error
    assert {p.name: p.read_bytes() for p in tmp_path.iterdir()} == before


def test_without_rerun_sdk_the_export_names_the_extra_in_one_line(tmp_path, monkeypatch):
    # A None entry in sys.modules makes `import rerun` raise ImportError, as if not installed.
    monkeypatch.setitem(sys.modules, "rerun", None)
    train = nao_episodes()
    review = rank_items(train, np.linspace(-1, 1, len(train)))
    with pytest.raises(DemoscrubError) as caught:
        export(train, review, None, tmp_path / "review.rrd")
    assert "demoscrub[rerun]" in str(caught.value) and "\n" not in str(caught.value)
    assert not (tmp_path / "review.rrd").exists()

    scored_files(tmp_path)
    result = CliRunner().invoke(cli, [
        "review", str(tmp_path / "train.csv"), "--scores", str(tmp_path / "scores.csv"),
        "--decisions", str(tmp_path / "d.json"), "--rerun", str(tmp_path / "cli.rrd"),
    ])
    assert result.exit_code == 2
    lines = [line for line in result.output.splitlines() if line.strip()]
    assert len(lines) == 1 and "pip install 'demoscrub[rerun]'" in lines[0], lines
    assert not (tmp_path / "cli.rrd").exists()
