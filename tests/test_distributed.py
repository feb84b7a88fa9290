"""torch.distributed influence: two gloo processes give the single-process result."""

from __future__ import annotations

import os
import socket

import numpy as np
import pandas as pd
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from click.testing import CliRunner
from conftest import make_sets

from demoscrub.cli.core import influence
from demoscrub.data.io import write_demoset
from demoscrub.influence import distributed
from demoscrub.influence.functional import FlatPolicy
from demoscrub.influence.scores import influence_scores
from demoscrub.pipeline import compute_influence, fit_policy
from demoscrub.policies.io import save_policy


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def torchrun_env(rank: int, size: int, port: int) -> dict[str, str]:
    """The variables torchrun sets for each process."""
    return {
        "MASTER_ADDR": "127.0.0.1",
        "MASTER_PORT": str(port),
        "RANK": str(rank),
        "LOCAL_RANK": str(rank),
        "WORLD_SIZE": str(size),
    }


def run_cli(rank, size, port, args, errors):
    os.environ.update(torchrun_env(rank, size, port))
    torch.set_num_threads(1)
    result = CliRunner().invoke(influence, args)
    if result.exit_code != 0:
        errors.put((rank, result.output, repr(result.exception)))


def run_library(rank, size, port, args, results):
    os.environ.update(torchrun_env(rank, size, port))
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=size)
    try:
        result = distributed.sharded_influence(*args, **EXACT_CG)
        results.put((rank, result.influence, result.diagnostics["processes"]))
    finally:
        dist.destroy_process_group()


# A tight float64 CG, so that the only difference left is the order of floating-point sums.
EXACT_CG = {"solver": "cg", "precision": "double", "cg_tol": 1e-12, "batch_size": 50}


def tensors(policy, train, ref):
    flat = FlatPolicy(policy.module, l2=policy.info["derivation"]["l2"])
    as_t = torch.as_tensor
    return (flat, flat.theta(), as_t(train.states), as_t(train.actions), as_t(ref.states),
            as_t(ref.actions))


@pytest.fixture(scope="module")
def problem():
    train, ref, _ = make_sets(n_train=201, n_ref=67, seed=4)
    policy, _ = fit_policy(train, "mlp", hidden=(8,), max_iter=100)
    return train, ref, policy


def test_shards_partition_the_rows():
    for n, size in ((10, 3), (7, 7), (2, 3)):
        rows = [distributed.shard(n, r, size) for r in range(size)]
        assert np.concatenate([np.arange(n)[s] for s in rows]).tolist() == list(range(n))
        assert max(s.stop - s.start for s in rows) - min(s.stop - s.start for s in rows) <= 1


def test_two_processes_equal_one(problem):
    """Sharded gradients, all-reduced HVPs, CG and the gathered JVP: the result equals the
    one-process result on every process."""
    train, ref, policy = problem
    args = tensors(policy, train, ref)
    single = influence_scores(*args, **EXACT_CG).influence
    ctx = mp.get_context("fork")
    results = ctx.Queue()
    port = free_port()
    procs = [ctx.Process(target=run_library, args=(r, 2, port, args, results)) for r in range(2)]
    for p in procs:
        p.start()
    got = dict((rank, (values, n)) for rank, values, n in (results.get(timeout=60) for _ in procs))
    for p in procs:
        p.join(timeout=30)
    assert all(p.exitcode == 0 for p in procs)
    for rank in (0, 1):
        values, processes = got[rank]
        assert processes == 2
        np.testing.assert_allclose(values, single, rtol=1e-9, atol=1e-14)


def test_torchrun_cli_writes_the_single_process_csv(problem, tmp_path):
    """``torchrun --nproc-per-node 2 -m demoscrub influence`` (its environment, two forked
    processes): only rank 0 writes, and the CSV equals the one-process CSV."""
    train, ref, policy = problem
    write_demoset(train, tmp_path / "train.csv")
    write_demoset(ref, tmp_path / "ref.csv")
    save_policy(policy, tmp_path / "policy.pt")
    common = [str(tmp_path / "train.csv"), str(tmp_path / "ref.csv"), "--policy",
              str(tmp_path / "policy.pt"), "--detector", "paper", "--solver", "direct",
              "--quiet"]
    one = CliRunner().invoke(influence, [*common, "--out", str(tmp_path / "one.csv")])
    assert one.exit_code == 0, one.output
    ctx = mp.get_context("fork")
    errors = ctx.Queue()
    port = free_port()
    args = [*common, "--out", str(tmp_path / "two.csv")]
    procs = [ctx.Process(target=run_cli, args=(r, 2, port, args, errors)) for r in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(timeout=60)
    assert errors.empty(), errors.get()
    assert all(p.exitcode == 0 for p in procs)
    a, b = pd.read_csv(tmp_path / "one.csv"), pd.read_csv(tmp_path / "two.csv")
    assert list(a.columns) == list(b.columns)
    assert (a["row"] == b["row"]).all() and (a["negative"] == b["negative"]).all()
    np.testing.assert_allclose(b["score"], a["score"], rtol=1e-8, atol=1e-14)


def test_device_option_rejects_a_missing_gpu(problem):
    train, ref, policy = problem
    if torch.cuda.is_available():
        pytest.skip("a CUDA device is present")
    from demoscrub.errors import DemoscrubError

    with pytest.raises(DemoscrubError, match="no CUDA device"):
        compute_influence(policy, train, ref, device="cuda")


def test_device_option_on_cpu_matches_the_default(problem):
    train, ref, policy = problem
    default = compute_influence(policy, train, ref, solver="cg").influence
    placed = compute_influence(policy, train, ref, solver="cg", device="cpu")
    np.testing.assert_array_equal(placed.influence, default)
    assert placed.diagnostics["device"] == "cpu"
