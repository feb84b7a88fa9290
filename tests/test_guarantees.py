"""What demoscrub guarantees about a user's files, each tried the way a user would break it:
inputs are never modified, outputs are written all together or not at all, columns are matched by
name, and every mistake is one line with exit status 2."""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch
from click.testing import CliRunner
from conftest import make_sets

from demoscrub.atomic import is_temporary
from demoscrub.cli.main import cli
from demoscrub.data.io import write_demoset


def run(*args):
    return CliRunner().invoke(cli, [str(a) for a in args])


def digests(folder: Path) -> dict[str, str]:
    return {
        p.name: hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(folder.iterdir())
        if p.is_file()
    }


def assert_one_line_error(result, fragment: str = "") -> None:
    assert result.exit_code == 2, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("demoscrub: error:"), result.output
    assert fragment in lines[0], lines[0]
    assert isinstance(result.exception, SystemExit)


@pytest.fixture
def files(tmp_path):
    train, ref, _ = make_sets(n_train=80, n_ref=40, bad_frac=0.1, seed=2)
    write_demoset(train, tmp_path / "train.csv")
    write_demoset(ref, tmp_path / "ref.csv")
    write_demoset(ref, tmp_path / "test.csv")
    assert run("train", tmp_path / "train.csv", "--policy", "linear", "--out",
               tmp_path / "lin.pt", "-q").exit_code == 0
    (tmp_path / "limits.json").write_text('{"action.0": [-100, 100]}')
    return tmp_path


LIN = ["--policy", "linear", "-q"]

#: Every command with every output option, and the inputs each could be pointed at.
COMMANDS = {
    "train": (["train", "train.csv", *LIN, "--limits", "limits.json"], ["--out"],
              ["train.csv", "limits.json"]),
    "influence": (["influence", "train.csv", "ref.csv", *LIN, "--limits", "limits.json"],
                  ["--out", "--episodes-csv"], ["train.csv", "ref.csv", "limits.json"]),
    "clean": (["clean", "train.csv", "ref.csv", *LIN, "--limits", "limits.json"],
              ["--out", "--removed", "--episodes-csv", "--figure"],
              ["train.csv", "ref.csv", "limits.json"]),
    "clean-policy": (["clean", "train.csv", "ref.csv", "--policy", "lin.pt", "-q"],
                     ["--out", "--removed"], ["lin.pt"]),
    "evaluate": (["evaluate", "lin.pt", "test.csv"], ["--errors"], ["lin.pt", "test.csv"]),
}
DEFAULT_OUT = {"train": "new.pt", "influence": "scores.csv", "clean": "imp.csv",
               "clean-policy": "imp.csv", "evaluate": None}
CASES = [
    (name, option, target)
    for name, (_, options, inputs) in COMMANDS.items()
    for option in options
    for target in inputs
]


@pytest.mark.parametrize(("name", "option", "target"), CASES)
def test_no_output_option_overwrites_an_input(files, name, option, target):
    base, _, _ = COMMANDS[name]
    args = [files / a if (files / a).exists() else a for a in base]
    if option != "--out" and DEFAULT_OUT[name]:
        args += ["--out", files / DEFAULT_OUT[name]]
    before = digests(files)
    result = run(*args, option, files / target)
    assert_one_line_error(result, "would overwrite the input")
    assert digests(files) == before


@pytest.mark.parametrize(
    ("target", "extra"),
    [("angles.csv", []), ("frames/out.csv", []), ("frames/video_000000000000_keypoints.json", [])],
)
def test_record_never_writes_over_or_into_its_inputs(tmp_path, target, extra):
    from fixtures_datasets import write_angles, write_openpose_frames

    frames = write_openpose_frames(tmp_path / "frames")
    write_angles(tmp_path / "angles.csv", frames)
    before = digests(tmp_path) | digests(frames)
    result = run("record", frames, "--angles", tmp_path / "angles.csv", "--out",
                 tmp_path / target, *extra)
    assert_one_line_error(result)
    assert digests(tmp_path) | digests(frames) == before


@pytest.mark.parametrize("link", ["symlink", "hardlink"])
def test_an_output_that_is_a_link_to_an_input_is_refused(files, link):
    (os.symlink if link == "symlink" else os.link)(files / "train.csv", files / "alias.csv")
    before = digests(files)
    result = run("clean", files / "train.csv", files / "ref.csv", *LIN, "--out",
                 files / "alias.csv")
    assert_one_line_error(result, "would overwrite the input TRAIN")
    assert digests(files) == before


def test_two_outputs_on_one_path_are_refused(files):
    before = digests(files)
    result = run("clean", files / "train.csv", files / "ref.csv", *LIN, "--out",
                 files / "imp.csv", "--removed", files / "imp.csv")
    assert_one_line_error(result, "--out and --removed are both")
    assert digests(files) == before


@pytest.mark.parametrize(
    ("extra", "fragment"),
    [
        (["--removed", "train.csv/rem.csv"], "cannot write"),
        (["--figure", "fig.csv"], "--figure"),
        (["--removed", "rem.txt"], "--removed"),
        (["--out", "imp.xlsx"], "a table result is written as"),
    ],
)
def test_a_bad_output_is_refused_before_any_work_and_nothing_is_written(files, extra, fragment):
    args = ["clean", files / "train.csv", files / "ref.csv", "--policy", "mlp", "-q"]
    if "--out" not in extra:
        args += ["--out", files / "imp.csv"]
    before = digests(files)
    start = time.perf_counter()
    result = run(*args, *[files / e if "." in e else e for e in extra])
    assert_one_line_error(result, fragment)
    # Deriving the MLP alone takes longer than this: the refusal came before any work.
    assert time.perf_counter() - start < 2.0
    assert digests(files) == before


def test_a_failure_while_writing_leaves_no_output_at_all(files, monkeypatch):
    import demoscrub.data.episodic as episodic

    def broken(table, path):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(episodic, "plot_episode_influence", broken)
    before = digests(files)
    result = CliRunner().invoke(cli, [str(a) for a in (
        "clean", files / "train.csv", files / "ref.csv", *LIN, "--out", files / "imp.csv",
        "--removed", files / "rem.csv", "--episodes-csv", files / "ep.csv",
        "--figure", files / "ep.png",
    )])
    assert result.exit_code != 0
    assert sorted(p.name for p in files.iterdir()) == sorted(before)
    assert digests(files) == before


def test_clean_with_a_full_dataset_folder_refuses_before_writing(tmp_path):
    from fixtures_datasets import task_sets, write_lerobot_v30

    dataset = write_lerobot_v30(tmp_path / "ds", task_sets()[0])
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("mine")
    result = run("clean", dataset, "--train-episodes", "0,1,2,3,4,5", "--ref-episodes", "6,7",
                 "--policy", "linear", "-q", "--out", tmp_path / "removal.json",
                 "--out-dataset", tmp_path / "full")
    assert_one_line_error(result, "exists and is not an empty folder")
    assert not (tmp_path / "removal.json").exists()
    assert (tmp_path / "full" / "keep.txt").read_text() == "mine"


def _permuted(path: Path, out: Path) -> None:
    frame = pd.read_csv(path)
    frame[list(reversed(frame.columns))].to_csv(out, index=False)


def test_reference_columns_are_matched_by_name(files):
    _permuted(files / "ref.csv", files / "ref_permuted.csv")
    for ref in ("ref.csv", "ref_permuted.csv"):
        assert run("influence", files / "train.csv", files / ref, *LIN, "--detector", "paper",
                   "--out", files / f"scores_{ref}").exit_code == 0
    a = pd.read_csv(files / "scores_ref.csv")
    b = pd.read_csv(files / "scores_ref_permuted.csv")
    np.testing.assert_allclose(a["score"], b["score"], rtol=1e-9, atol=1e-12)


def test_evaluate_matches_test_columns_by_name(files):
    _permuted(files / "test.csv", files / "test_permuted.csv")
    scores = [run("evaluate", files / "lin.pt", files / t).output
              for t in ("test.csv", "test_permuted.csv")]
    assert scores[0] == scores[1] and scores[0].startswith("PCR")


@pytest.mark.parametrize("command", ["influence", "evaluate"])
def test_a_renamed_column_is_refused_naming_missing_and_extra(files, command):
    frame = pd.read_csv(files / "ref.csv").rename(columns={"state.1": "state.one"})
    frame.to_csv(files / "renamed.csv", index=False)
    if command == "influence":
        result = run("influence", files / "train.csv", files / "renamed.csv", *LIN,
                     "--out", files / "s.csv")
    else:
        result = run("evaluate", files / "lin.pt", files / "renamed.csv")
    assert_one_line_error(result, "missing 'state.1', extra 'state.one'")


def test_a_duplicated_header_is_refused(files):
    text = (files / "ref.csv").read_text().splitlines()
    header = text[0].split(",")
    header[header.index("state.1")] = "state.0"
    (files / "dup.csv").write_text("\n".join([",".join(header), *text[1:]]) + "\n")
    result = run("influence", files / "train.csv", files / "dup.csv", *LIN, "--out",
                 files / "s.csv")
    assert_one_line_error(result, "column 'state.0' appears more than once")


FLOAT_OPTIONS = [
    (["clean", "train.csv", "ref.csv", "--out", "o.csv"], "--alpha"),
    (["clean", "train.csv", "ref.csv", "--out", "o.csv"], "--l2"),
    (["clean", "train.csv", "ref.csv", "--out", "o.csv"], "--damping"),
    (["influence", "train.csv", "ref.csv", "--out", "o.csv"], "--l2"),
    (["influence", "train.csv", "ref.csv", "--out", "o.csv"], "--damping"),
    (["train", "train.csv", "--out", "o.pt"], "--l2"),
    (["evaluate", "lin.pt", "test.csv"], "--pcr-threshold"),
]


@pytest.mark.parametrize("value", ["nan", "inf", "-inf"])
@pytest.mark.parametrize(("args", "option"), FLOAT_OPTIONS)
def test_float_options_refuse_nan_and_infinity(files, args, option, value):
    result = run(*[files / a if "." in a else a for a in args], option, value)
    assert result.exit_code == 2
    assert "is not a finite number" in result.output or "not in the range" in result.output
    assert not (files / "o.csv").exists() and not (files / "o.pt").exists()


def test_values_too_large_to_train_on_are_refused_and_no_policy_is_written(files):
    frame = pd.read_csv(files / "train.csv")
    frame.loc[3, "action.0"] = 1e308
    frame.to_csv(files / "huge.csv", index=False)
    for spec in ("linear", "mlp"):
        result = run("train", files / "huge.csv", "--policy", spec, "--out", files / "p.pt", "-q")
        assert_one_line_error(result, "line 5, column 'action.0': 1e+308 is too large to train")
        assert not (files / "p.pt").exists()
    frame = pd.read_csv(files / "train.csv")
    frame.loc[:, [c for c in frame if c.startswith("state.")]] = 1e308
    frame.to_csv(files / "huge_states.csv", index=False)
    result = run("train", files / "huge_states.csv", *LIN, "--out", files / "p.pt")
    assert_one_line_error(result, "too large to train on")


def test_an_implausible_row_is_named_in_one_warning(files):
    frame = pd.read_csv(files / "train.csv")
    frame.loc[7, [c for c in frame if c.startswith("state.")]] = 1e100
    frame.to_csv(files / "spike.csv", index=False)
    result = subprocess.run(
        [sys.executable, "-m", "demoscrub", "influence", str(files / "spike.csv"),
         str(files / "ref.csv"), *LIN, "--out", str(files / "s.csv")],
        capture_output=True, text=True,
    )
    assert result.returncode == 0, result.stderr
    warnings = [line for line in result.stderr.splitlines() if "warning" in line]
    assert len(warnings) == 1 and "(line 9)" in warnings[0], result.stderr
    # Nothing but demoscrub's own lines reaches the terminal (no numpy RuntimeWarning).
    assert all(line.startswith("demoscrub: ") for line in result.stderr.splitlines())


def test_a_key_joint_at_zero_zero_is_named_in_one_warning_and_a_clean_set_gets_none(files):
    frame = pd.read_csv(files / "train.csv")
    states = [c for c in frame if c.startswith("state.")]
    frame = frame.rename(columns={states[0]: "state.LWrist_x", states[1]: "state.LWrist_y"})
    frame.to_csv(files / "joints.csv", index=False)
    command = [sys.executable, "-m", "demoscrub", "influence", str(files / "joints.csv"),
               str(files / "ref.csv"), "--policy", "linear", "-q", "--out"]
    reference = pd.read_csv(files / "ref.csv").rename(
        columns={states[0]: "state.LWrist_x", states[1]: "state.LWrist_y"})
    reference.to_csv(files / "ref.csv", index=False)
    clean = subprocess.run(command + [str(files / "a.csv")], capture_output=True, text=True)
    assert clean.returncode == 0 and "warning" not in clean.stderr, clean.stderr
    frame.loc[[3, 11], ["state.LWrist_x", "state.LWrist_y"]] = 0.0
    frame.loc[5, "state.LWrist_x"] = 0.0  # one coordinate at zero is a position, not a miss
    frame.to_csv(files / "joints.csv", index=False)
    result = subprocess.run(command + [str(files / "b.csv")], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr
    warnings = [line for line in result.stderr.splitlines() if "warning" in line]
    assert len(warnings) == 1, result.stderr
    assert "2 demonstration(s)" in warnings[0]
    assert "line 5 LWrist, line 13 LWrist" in warnings[0], warnings[0]


@pytest.mark.parametrize("damage", ["shapes", "no-config", "names", "truncated"])
def test_a_damaged_policy_file_is_one_line(files, damage):
    payload = torch.load(files / "lin.pt", weights_only=True)
    if damage == "shapes":
        payload["state_dict"] = {k: torch.zeros(7, 7) for k in payload["state_dict"]}
    elif damage == "no-config":
        del payload["config"]
    elif damage == "names":
        payload["state_names"] = payload["state_names"][:1]
    torch.save(payload, files / "bad.pt")
    if damage == "truncated":
        data = (files / "lin.pt").read_bytes()
        (files / "bad.pt").write_bytes(data[: len(data) // 2])
    result = run("evaluate", files / "bad.pt", files / "test.csv")
    assert_one_line_error(result, "bad.pt")


def test_train_and_evaluate_read_robomimic_files(tmp_path):
    from fixtures_datasets import write_robomimic

    path = write_robomimic(tmp_path / "demo.hdf5")
    keys = ["--obs-keys", "robot0_eef_pos,robot0_gripper_qpos"]
    result = run("train", path, *keys, "--mask", "better", *LIN, "--out", tmp_path / "p.pt")
    assert result.exit_code == 0, result.output
    result = run("evaluate", tmp_path / "p.pt", path, *keys, "--mask", "worse_okay")
    assert result.exit_code == 0 and result.output.startswith("PCR"), result.output


def _temporaries(folder: Path) -> list[str]:
    return [p.name for p in folder.iterdir() if is_temporary(p.name)]


SLOW_WRITER = """
import signal, sys, time
# Ctrl-C as a terminal delivers it, even where the tests run in the background (whose children
# inherit SIGINT ignored).
signal.signal(signal.SIGINT, signal.default_int_handler)
import demoscrub.data.io as io
original = io.write_demoset
def slow(demoset, path):
    original(demoset, path)
    print("written", flush=True)
    time.sleep(60)
io.write_demoset = slow
import demoscrub.cli.core as core
core.write_demoset = slow
from demoscrub.cli.main import cli
cli(sys.argv[1:], prog_name="demoscrub")
"""


def _start_slow_clean(files: Path) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", SLOW_WRITER, "clean", str(files / "train.csv"),
         str(files / "ref.csv"), *LIN, "--out", str(files / "imp.csv"), "--removed",
         str(files / "rem.csv")],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT, signal.SIGHUP])
def test_a_signal_while_writing_leaves_neither_output_nor_temporary_files(files, signum):
    before = digests(files)
    process = _start_slow_clean(files)
    assert process.stdout.readline().strip() == "written"
    assert _temporaries(files), "the outputs were being written to temporary files"
    process.send_signal(signum)
    _, stderr = process.communicate(timeout=30)
    assert process.returncode == 128 + signum, stderr
    assert "Traceback" not in stderr
    assert _temporaries(files) == []
    assert digests(files) == before


def test_the_next_run_removes_what_a_killed_run_left_and_nothing_else(files):
    process = _start_slow_clean(files)
    assert process.stdout.readline().strip() == "written"
    process.kill()
    process.wait(timeout=30)
    left = _temporaries(files)
    assert left and not (files / "imp.csv").exists()
    # Files a user (or a run still alive) owns look alike but are not stale temporaries.
    mine = [".imp.csv.backup", f".imp.csv.demoscrub-{os.getpid()}-abc.part.csv", "imp.part.csv"]
    for name in mine:
        (files / name).write_text("keep")
    assert run("clean", files / "train.csv", files / "ref.csv", *LIN,
               "--out", files / "imp.csv").exit_code == 0
    assert not any((files / name).exists() for name in left)
    assert all((files / name).read_text() == "keep" for name in mine)
