"""Training-step benchmark (run by ``nox -s bench``): where a training step's time goes, and how
fast the default training command runs against an earlier commit.

1. **Breakdown** (this code, in-process): one training step of LMCNet at batch 8 with N = 500,
   1000 and 2000 (synthetic static pairs, every pair of a batch with N matches, as the default
   data stream makes them) split into its stages, timed in turns over ``--repeat`` rounds:
   ``data`` (making the batch: the pairs and their virtual matches), ``eig`` (graph + k_e = 32
   eigenpairs of the batch, which the data workers compute), ``forward``, ``loss_cls``,
   ``loss_geom`` (the geometric loss), ``backward`` (of both losses), ``optimizer`` (Adam), and
   the whole ``step``; and ``data_without_virtual``, the data stage as the default command makes
   it (no virtual matches while the geometric loss cannot start; not part of the ``step``).
   Reported: median ms, steps/s and matches/s, and for the stages with
   matrix products their ratio to the FLOP-limit time: the FLOPs counted by
   ``torch.utils.flop_counter`` divided by the GEMM rate measured in the same run (128 x 128
   by 128 x 16000 float32 products, the network's shape).
2. **Against a commit** (``--against REV``): the default ``python -m lmc_kornia.train`` (the
   quick profile) of this checkout and of REV (a ``git worktree`` of it), ``--steps`` steps each,
   alternating the two ``--rounds`` times in subprocesses (same machine, same data, same
   settings); each run's steady-state seconds per step come from a timing callback
   (``benchmarks/step_timer.py``), the first 10 steps left out. Reported: both medians and
   their ratio.

Prints one JSON document (ratios measured in one run). Example::

    python benchmarks/bench_train.py --against f1bfd7b
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

ROOT = Path(__file__).resolve().parents[1]


def gemm_rate(n: int = 16000, repeat: int = 20) -> float:
    """FLOP/s of the network's typical product, a (128, 128) weight by a (128, n) block."""
    w, x = torch.randn(1, 128, 128), torch.randn(1, 128, n)
    for _ in range(3):
        torch.bmm(w, x)
    ts = []
    for _ in range(repeat):
        t = time.perf_counter()
        torch.bmm(w, x)
        ts.append(time.perf_counter() - t)
    return 2 * 128 * 128 * n / statistics.median(ts)


def _flops(fn: Callable[[], object]) -> int:
    with FlopCounterMode(display=False) as counter:
        fn()
    return int(counter.get_total_flops())


def breakdown(n: int, repeat: int, peak: float) -> dict:
    """Median ms of every stage of a training step at batch 8 and N matches per pair."""
    from lmc_kornia.data import SyntheticConfig, pad_collate
    from lmc_kornia.data.datasets.synthetic_module import SyntheticStream
    from lmc_kornia.data.pipeline.stream import Draw
    from lmc_kornia.graph import laplacian_eigs
    from lmc_kornia.model import LMCNet
    from lmc_kornia.training.losses import balanced_bce, geometric_loss
    from lmc_kornia.training.module import _fused_if_supported

    torch.manual_seed(0)
    stream = SyntheticStream(SyntheticConfig(n_range=(n, n)))
    net = LMCNet().train()
    # the optimizer the training module builds (fused Adam where torch has the kernel)
    opt = _fused_if_supported(functools.partial(torch.optim.Adam, lr=1e-3), list(net.parameters()))
    state: dict = {}
    j = [0]

    def data():
        j[0] += 1
        state["batch"] = pad_collate([stream[Draw(0, j[0], k, 0)] for k in range(8)])

    def eig():
        b = state["batch"]
        state["eig"] = laplacian_eigs(b["xs"], 32, mask=b["mask"])

    def forward():
        b = state["batch"]
        state["logits"] = net(b["xs"], eigvals=state["eig"][0], eigvecs=state["eig"][1], mask=b["mask"])

    def loss_cls():
        b = state["batch"]
        state["loss"] = balanced_bce(state["logits"], b["labels"], b["mask"])

    def loss_geom():
        b = state["batch"]
        state["loss"] = state["loss"] + 0.5 * geometric_loss(
            state["logits"], b["xs"], b["virtual"], 0.1, b["mask"]
        )

    def backward():
        opt.zero_grad(set_to_none=True)
        state["loss"].backward()

    def optimizer():
        opt.step()

    stages = {"data": data, "eig": eig, "forward": forward, "loss_cls": loss_cls, "loss_geom": loss_geom}
    stages.update(backward=backward, optimizer=optimizer)
    for fn in stages.values():  # warm up, and the state every stage needs
        fn()
    times: dict[str, list[float]] = {k: [] for k in stages}
    steps = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        for k, fn in stages.items():
            t = time.perf_counter()
            fn()
            times[k].append(time.perf_counter() - t)
        steps.append(time.perf_counter() - t0)
    ms = {k: 1000 * statistics.median(v) for k, v in times.items()}
    ms["step"] = 1000 * statistics.median(steps)
    # the data stage as the training command makes it when the geometric loss cannot start
    # within the run (the quick profile): pairs without virtual correspondences
    plain = SyntheticStream(SyntheticConfig(n_range=(n, n), virtual=False))
    no_virtual = []
    for _ in range(repeat):
        j[0] += 1
        t = time.perf_counter()
        pad_collate([plain[Draw(0, j[0], k, 0)] for k in range(8)])
        no_virtual.append(time.perf_counter() - t)
    ms["data_without_virtual"] = 1000 * statistics.median(no_virtual)
    fwd_flops = _flops(forward)
    loss_cls()
    loss_geom()
    bwd_flops = _flops(backward)
    out = {
        "ms": {k: round(v, 2) for k, v in ms.items()},
        "steps_per_s": round(1000 / ms["step"], 3),
        "matches_per_s": round(8 * n * 1000 / ms["step"]),
        "gflop": {"forward": round(fwd_flops / 1e9, 2), "backward": round(bwd_flops / 1e9, 2)},
        "ratio_to_flop_limit": {
            "forward": round(ms["forward"] / 1000 / (fwd_flops / peak), 2),
            "backward": round(ms["backward"] / 1000 / (bwd_flops / peak), 2),
        },
    }
    return out


def _worktree(rev: str) -> Path:
    path = Path(tempfile.mkdtemp(prefix="lmc_base_")) / "base"
    subprocess.run(
        ["git", "-C", str(ROOT), "worktree", "add", "--detach", str(path), rev],
        check=True,
        capture_output=True,
    )
    return path


def _train_run(src: Path, steps: int, out: Path) -> list[float]:
    """Seconds per step of the default training command run from ``src`` (a checkout)."""
    timer = out / "steps.json"
    cmd = [
        sys.executable,
        "-m",
        "lmc_kornia.train",
        f"hydra.run.dir={out}",
        f"trainer.max_steps={steps}",
        f"trainer.val_check_interval={10 * steps}",
        "lmf=null",
        "+callbacks.step_timer._target_=step_timer.StepTimer",
        f"+callbacks.step_timer.path={timer}",
    ]
    env = {**os.environ, "PYTHONPATH": f"{src / 'src'}{os.pathsep}{ROOT / 'benchmarks'}"}
    res = subprocess.run(cmd, cwd=out, env=env, capture_output=True, text=True)
    if not timer.is_file():
        raise RuntimeError(f"training from {src} failed:\n{res.stdout[-2000:]}\n{res.stderr[-3000:]}")
    return json.loads(timer.read_text())["step_s"][10:]


def against(rev: str, steps: int, rounds: int) -> dict:
    """The default training command of this checkout and of ``rev``, alternating."""
    base = _worktree(rev)
    per: dict[str, list[float]] = {"this": [], rev: []}
    try:
        for _ in range(rounds):
            for name, src in (("this", ROOT), (rev, base)):
                with tempfile.TemporaryDirectory() as tmp:
                    per[name].append(statistics.median(_train_run(src, steps, Path(tmp))))
    finally:
        subprocess.run(
            ["git", "-C", str(ROOT), "worktree", "remove", "--force", str(base)], capture_output=True
        )
    med = {k: statistics.median(v) for k, v in per.items()}
    return {
        "rev": rev,
        "steps_per_run": steps,
        "rounds": rounds,
        "s_per_step": {k: [round(x, 4) for x in v] for k, v in per.items()},
        "median_s_per_step": {k: round(v, 4) for k, v in med.items()},
        "speedup": round(med[rev] / med["this"], 2),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, nargs="+", default=[500, 1000, 2000])
    ap.add_argument("--repeat", type=int, default=8)
    ap.add_argument("--against", default=None, help="a git revision to compare the default training with")
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--default-malloc", action="store_true", help="do not call lmc_kornia.tune_malloc()")
    args = ap.parse_args()
    from lmc_kornia import tune_malloc

    tuned = False if args.default_malloc else tune_malloc()
    peak = gemm_rate()
    doc: dict = {
        "host": platform.processor() or platform.machine(),
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "malloc_tuned": tuned,
        "gemm_gflop_per_s": round(peak / 1e9, 1),
        "breakdown": {str(n): breakdown(n, args.repeat, peak) for n in args.n},
    }
    if args.against:
        try:
            doc["against"] = against(args.against, args.steps, args.rounds)
        except RuntimeError as err:  # keep the breakdown; say why the comparison failed
            doc["against"] = {"rev": args.against, "error": str(err)[-3000:]}
    print(json.dumps(doc, indent=2))


if __name__ == "__main__":
    np.seterr(all="ignore")
    main()
