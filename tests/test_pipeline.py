"""The front door: the Python call the README shows and the command line give the same result."""

from __future__ import annotations

import pandas as pd
from click.testing import CliRunner
from conftest import make_sets

from demoscrub.cli.main import cli
from demoscrub.data.io import read_demoset, write_demoset
from demoscrub.pipeline import clean


def test_the_readme_call_and_the_cli_keep_the_same_demonstrations(tmp_path):
    train, ref, _ = make_sets(n_train=150, n_ref=60, bad_frac=0.1, seed=4)
    write_demoset(train, tmp_path / "train.csv")
    write_demoset(ref, tmp_path / "ref.csv")
    result = CliRunner().invoke(cli, [
        "clean", str(tmp_path / "train.csv"), str(tmp_path / "ref.csv"), "--policy", "mlp",
        "--seed", "0", "--out", str(tmp_path / "improved.csv"), "-q",
    ])
    assert result.exit_code == 0, result.output
    train, ref = read_demoset(tmp_path / "train.csv"), read_demoset(tmp_path / "ref.csv")
    outcome = clean(train, ref, "mlp", seed=0)
    by_cli = pd.read_csv(tmp_path / "improved.csv")["id"].tolist()
    assert by_cli == outcome.improved(train).ids.tolist()
    assert len(by_cli) < len(train)
