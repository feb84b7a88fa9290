"""demoscrub side by side with the influence libraries: same policy, data and quantity.

    make bench-peers            (creates .venv-peers with benchmarks/requirements-peers.txt;
                                 N = 7200, the ConvNet and the 103k MLP; the quick set of methods)
    make bench-peers PEERS_ARGS=--full   (every method, each stopped at 20x demoscrub's time)
    .venv-peers/bin/python benchmarks/peers.py [--full] [--sizes 7200,100000] [--policies ...]

By default only the methods that answer the question the table asks run (:data:`QUICK_METHODS`:
the fastest exact peer, pyDVL's CG, its low-rank Arnoldi, and Kronfluence's EK-FAC and K-FAC),
each stopped at 10x demoscrub's time (at least 60 s): a stopped peer is more than 10x slower.
``--full`` runs every method of :data:`METHODS` with the 20x limit.

The quantity: every training demonstration's influence on the mean reference loss (eq. 11) at the
same theta_hat, with the same damped curvature H + lambda I (lambda = l2 + 1e-3 x the largest
eigenvalue of H, given to every library). The exact reference is demoscrub's float64 CG to a
relative residual of 1e-10. Each method runs in its own process (wall time of the computation,
peak resident memory of the process) under a timeout and a memory cap; configurations that
cannot finish (a dense K x K Hessian for K = 100k) are skipped and said so. The libraries'
sign and 1/N conventions differ, so each result is brought to demoscrub's by a least-squares
scale before Pearson, Spearman, sign agreement and the largest error relative to max |I_n| are
computed.
"""

from __future__ import annotations

import argparse
import importlib
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F  # noqa: N812

sys.path.insert(0, str(Path(__file__).parent))
from influence_scaling import task_batch  # noqa: E402

N_REF = 2292
#: Training demonstrations per batch where a peer forms per-demonstration gradients.
TRAIN_CHUNK = 1024
DIRECT_MAX_PARAMS = 20_000
METHODS = (
    "demoscrub",
    "pydvl-direct",
    "pydvl-cg",
    "pydvl-arnoldi",
    "pydvl-lissa",
    "captum-naive",
    "captum-arnoldi",
    "captum-tracincp",
    "kronfluence-ekfac",
    "kronfluence-kfac",
    "dattri-cg",
)
#: The methods ``make bench-peers`` runs unless ``--full`` is given.
QUICK_METHODS = ("demoscrub", "pydvl-cg", "pydvl-arnoldi", "kronfluence-ekfac", "kronfluence-kfac")


IMPORTS = {
    "demoscrub": "demoscrub.influence.scores",
    "pydvl": "pydvl.influence.torch",
    "captum": "captum.influence",
    "kronfluence": "kronfluence.analyzer",
    "dattri": "dattri.algorithm.influence_function",
}


def load_problem(folder: Path):
    saved = torch.load(folder / "problem.pt", weights_only=False)
    return saved["module"], saved["data"], saved["reg"], saved["l2"], saved["damping"]


def loader(states, actions, batch_size):
    data = torch.utils.data.TensorDataset(states, actions)
    return torch.utils.data.DataLoader(data, batch_size=batch_size, shuffle=False)


def per_example_mse(predicted, target):
    """One loss per example: a demonstration's MSE, or for the reference set stacked as one
    example [1, M, k], the mean reference loss."""
    return ((predicted - target) ** 2).mean(dim=tuple(range(1, predicted.dim())))


def run_demoscrub(module, data, reg, l2, damping):
    from demoscrub.influence.functional import FlatPolicy
    from demoscrub.influence.scores import influence_scores

    flat = FlatPolicy(module, l2=l2)
    result = influence_scores(flat, flat.theta(), *data, damping=damping, batch_size=1 << 20)
    return result.influence


def run_pydvl(kind, module, data, reg, l2, damping):
    from pydvl.influence.torch import (
        ArnoldiInfluence,
        CgInfluence,
        DirectInfluence,
        LissaInfluence,
    )

    s, a, rs, ra = data
    model = torch.nn.Sequential()
    model.add_module("policy", module)
    make = {
        "direct": lambda: DirectInfluence(model, F.mse_loss, regularization=reg),
        "cg": lambda: CgInfluence(model, F.mse_loss, regularization=reg, rtol=1e-6),
        "arnoldi": lambda: ArnoldiInfluence(model, F.mse_loss, regularization=reg, rank=50),
        "lissa": lambda: LissaInfluence(model, F.mse_loss, regularization=reg, maxiter=1000),
    }[kind]
    influence = make().fit(loader(s, a, 8192))
    # Averaging before the solve: the mean reference loss is one "test point" whose input is the
    # whole reference set (the policy maps [M, d] to [M, k], the loss is the mean over it).
    factors = influence.influence_factors(rs[None], ra[None])
    # Training demonstrations in batches, as pyDVL's sequential calculator takes a loader: all
    # at once would hold their N x K gradients (5.9 GB for the 103k MLP).
    chunks = [influence.influences_from_factors(factors, s[i : i + TRAIN_CHUNK],
                                                a[i : i + TRAIN_CHUNK])[0]
              for i in range(0, len(s), TRAIN_CHUNK)]
    return torch.cat(chunks)


def run_captum(kind, module, data, reg, l2, damping, folder):
    from captum.influence import NaiveInfluenceFunction, TracInCP
    from captum.influence._core.arnoldi_influence_function import ArnoldiInfluenceFunction

    s, a, rs, ra = data
    checkpoint = str(folder / "state.pt")
    torch.save(module.state_dict(), checkpoint)

    def load(model, path):
        model.load_state_dict(torch.load(path))
        return 1.0

    train = torch.utils.data.TensorDataset(s, a)
    common = {"checkpoints_load_func": load, "loss_fn": per_example_mse, "batch_size": 4096}
    if kind == "tracincp":
        method = TracInCP(module, train, [checkpoint], **common)
    else:
        cls = NaiveInfluenceFunction if kind == "naive" else ArnoldiInfluenceFunction
        # projection_dim=None: the naive method's exact Hessian, not its default rank-50 one.
        extra = {"hessian_reg": reg, "projection_dim": None if kind == "naive" else 50}
        method = cls(module, train, checkpoint, **common, **extra)
    # The reference set as one test example, as for pyDVL: one solve instead of M.
    scores = method.influence((rs[None], ra[None]), show_progress=False)
    return scores[0]


def run_kronfluence(kind, module, data, reg, l2, damping, folder):
    from kronfluence.analyzer import Analyzer, prepare_model
    from kronfluence.arguments import FactorArguments, ScoreArguments
    from kronfluence.task import Task

    s, a, rs, ra = data

    class MeanReferenceLoss(Task):
        def compute_train_loss(self, batch, model, sample=False):
            x, y = batch
            return F.mse_loss(model(x), y, reduction="sum")

        def compute_measurement(self, batch, model):
            x, y = batch
            return F.mse_loss(model(x), y, reduction="sum")

    task = MeanReferenceLoss()
    model = prepare_model(module, task)
    analyzer = Analyzer("peers", model, task, cpu=True, disable_tqdm=True,
                        output_dir=str(folder / "kronfluence"))
    train = torch.utils.data.TensorDataset(s, a)
    ref = torch.utils.data.TensorDataset(rs, ra)
    analyzer.fit_all_factors(kind, train, factor_args=FactorArguments(strategy=kind),
                             per_device_batch_size=4096)
    analyzer.compute_pairwise_scores(
        "scores", kind, ref, train, per_device_query_batch_size=len(ref),
        per_device_train_batch_size=4096,
        score_args=ScoreArguments(damping_factor=reg, aggregate_query_gradients=True),
    )
    return analyzer.load_pairwise_scores("scores")["all_modules"][0]


def run_dattri(module, data, reg, l2, damping):
    from dattri.algorithm.influence_function import IFAttributorCG
    from dattri.task import AttributionTask

    s, a, rs, ra = data

    def loss(params, batch):
        x, y = batch
        pred = torch.func.functional_call(module, params, x.reshape(-1, x.shape[-1]))
        return F.mse_loss(pred, y.reshape(pred.shape))

    task = AttributionTask(loss_func=loss, model=module, checkpoints=module.state_dict())
    attributor = IFAttributorCG(task, max_iter=200, tol=1e-7, regularization=reg)
    attributor.cache(loader(s, a, 8192))
    scores = attributor.attribute(loader(s, a, 8192), loader(rs, ra, len(rs)))
    return scores.mean(1)


def child(method: str, folder: Path, threads: int) -> dict:
    torch.set_num_threads(threads)
    module, data, reg, l2, damping = load_problem(folder)
    library, _, kind = method.partition("-")
    importlib.import_module(IMPORTS[library])  # import time is not the method's
    start = time.perf_counter()
    if library == "demoscrub":
        values = run_demoscrub(module, data, reg, l2, damping)
    elif library == "pydvl":
        values = run_pydvl(kind, module, data, reg, l2, damping)
    elif library == "captum":
        values = run_captum(kind, module, data, reg, l2, damping, folder)
    elif library == "kronfluence":
        values = run_kronfluence(kind, module, data, reg, l2, damping, folder)
    else:
        values = run_dattri(module, data, reg, l2, damping)
    seconds = time.perf_counter() - start
    values = torch.as_tensor(values).detach().double().reshape(-1).numpy()
    np.save(folder / f"{method}.npy", values)
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"seconds": seconds, "peak_mb": peak}


def agreement(values: np.ndarray, exact: np.ndarray) -> dict:
    from scipy.stats import pearsonr, spearmanr

    scale = float(values @ exact) / max(float(values @ values), 1e-300)
    aligned = scale * values
    return {
        "pearson": float(pearsonr(aligned, exact)[0]),
        "spearman": float(spearmanr(aligned, exact)[0]),
        "sign": float(np.mean(np.sign(aligned) == np.sign(exact))),
        "max_rel_err": float(np.abs(aligned - exact).max() / np.abs(exact).max()),
    }


def prepare(folder: Path, policy: str, n: int, max_iter: int, threads: int) -> dict:
    """Derive the policy once, and the exact reference influences, into ``folder``."""
    from demoscrub.experiments.generator import generate_benchmark
    from demoscrub.influence.functional import FlatPolicy
    from demoscrub.influence.scores import influence_scores
    from demoscrub.pipeline import fit_policy

    torch.set_num_threads(threads)
    bench = generate_benchmark("iid", seed=0)
    train, ref = bench.corrupted[0.08], bench.reference
    if n > len(train):
        from demoscrub.data.demoset import DemoSet

        s, a = task_batch(0, n, seed=1)
        rs, ra = task_batch(0, N_REF, seed=2)
        train, ref = DemoSet(s.numpy(), a.numpy()), DemoSet(rs.numpy(), ra.numpy())
    config = {"hidden": (256, 256, 128)} if policy == "mlp" else {}
    name = "convnet" if policy == "convnet" else "mlp"
    if name == "convnet" and train.state_dim % 2:
        config["coords"] = 1
    start = time.perf_counter()
    # Polished to a minimum: without it H + lambda I can be indefinite and CG stops early
    # (benchmarks/README.md, the 103k MLP at N = 100k).
    trained, report = fit_policy(train, name, max_iter=max_iter, **config)
    train_s = time.perf_counter() - start
    flat = FlatPolicy(trained.module, l2=report.l2)
    data = tuple(torch.as_tensor(x) for x in (train.states, train.actions, ref.states, ref.actions))
    exact = influence_scores(flat, flat.theta(), *data, solver="cg", precision="double",
                             cg_tol=1e-10, batch_size=1 << 20)
    damping = exact.diagnostics["damping"]
    torch.save({"module": trained.module, "data": data, "reg": report.l2 + damping,
                "l2": report.l2, "damping": damping}, folder / "problem.pt")
    np.save(folder / "exact.npy", exact.influence)
    return {"params": flat.n_params, "train_s": train_s, "grad_norm": report.grad_norm,
            "damping": damping, "exact_hvps": exact.diagnostics["hessian_vector_products"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="7200",
                        help="training set sizes, e.g. 7200,100000 (100k with the 103k MLP "
                        "takes hours on a small CPU)")
    parser.add_argument("--policies", default="convnet,mlp")
    parser.add_argument("--full", action="store_true",
                        help="every method, with --ratio-limit 20 unless given")
    parser.add_argument("--methods", help="comma-separated (default: the quick set, or every "
                        "method with --full)")
    parser.add_argument("--timeout", type=float, default=600,
                        help="the longest any method may run (seconds)")
    parser.add_argument("--ratio-limit", type=float,
                        help="stop a peer after this many times demoscrub's time (at least 60 s):"
                        " past it, its ratio is only bounded (default 10, with --full 20)")
    parser.add_argument("--max-iter", type=int, default=300)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--memory-gb", type=float, default=12)
    parser.add_argument("--child", nargs=2, metavar=("METHOD", "FOLDER"))
    args = parser.parse_args()
    if args.child:
        print(json.dumps(child(args.child[0], Path(args.child[1]), args.threads)))
        return
    methods = (args.methods.split(",") if args.methods
               else list(METHODS if args.full else QUICK_METHODS))
    if args.ratio_limit is None:
        args.ratio_limit = 20.0 if args.full else 10.0
    unknown = [m for m in methods if m not in METHODS]
    if unknown:
        parser.error(f"--methods: unknown {unknown[0]!r}; expected some of {', '.join(METHODS)}")
    for n in (int(x) for x in args.sizes.split(",")):
        for policy in args.policies.split(","):
            with tempfile.TemporaryDirectory() as tmp:
                folder = Path(tmp)
                info = prepare(folder, policy, n, args.max_iter, args.threads)
                print(f"\n{policy}, K = {info['params']}, N = {n}, M = {N_REF}: derived in "
                      f"{info['train_s']:.0f} s (|grad| {info['grad_norm']:.1e}), lambda = "
                      f"{info['damping']:.3g}; {args.threads} thread(s) per process", flush=True)
                print(f"{'method':20} {'time s':>8} {'x demoscrub':>11} {'peak MB':>8} "
                      f"{'Pearson':>8} {'Spearman':>8} {'sign':>6} {'max err':>8}", flush=True)
                exact = np.load(folder / "exact.npy")
                ours = None
                for method in methods:
                    dense = method in ("pydvl-direct", "captum-naive")
                    if dense and info["params"] > DIRECT_MAX_PARAMS:
                        print(f"{method:20} skipped: a dense {info['params']}^2 Hessian",
                              flush=True)
                        continue
                    timeout = args.timeout
                    if ours:
                        timeout = min(timeout, max(60.0, args.ratio_limit * ours))
                    row = measure(method, folder, timeout, args.threads, args.memory_gb)
                    if "error" in row:
                        timed_out = ours and "timeout" in row["error"]
                        bound = f" (> {timeout / ours:.0f}x)" if timed_out else ""
                        print(f"{method:20} {row['error']}{bound}", flush=True)
                        continue
                    ours = row["seconds"] if method == "demoscrub" else ours
                    fit = agreement(np.load(folder / f"{method}.npy"), exact)
                    ratio = f"{row['seconds'] / ours:.1f}" if ours else "-"
                    print(f"{method:20} {row['seconds']:>8.2f} {ratio:>11} "
                          f"{row['peak_mb']:>8.0f} {fit['pearson']:>8.4f} "
                          f"{fit['spearman']:>8.4f} {fit['sign']:>6.3f} "
                          f"{fit['max_rel_err']:>8.1e}", flush=True)


def measure(method: str, folder: Path, timeout: float, threads: int, memory_gb: float) -> dict:
    cmd = [sys.executable, __file__, "--threads", str(threads), "--child", method, str(folder)]
    limit = int(memory_gb * 2**30)

    def cap_memory() -> None:
        # A method that would exhaust the shared machine fails alone instead.
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))

    try:
        done = subprocess.run(
            cmd, capture_output=True, text=True, timeout=timeout, preexec_fn=cap_memory
        )
    except subprocess.TimeoutExpired:
        return {"error": f"stopped after the {timeout:.0f} s timeout"}
    if done.returncode != 0:
        lines = done.stderr.replace("\r", "\n").strip().splitlines()
        errors = [line for line in lines if "Error" in line] or lines or ["no output"]
        return {"error": f"failed: {errors[-1][:150]}"}
    return json.loads(done.stdout.strip().splitlines()[-1])


if __name__ == "__main__":
    main()
