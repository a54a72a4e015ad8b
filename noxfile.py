"""nox sessions: ``tests`` (default), ``realdata``, ``lint``, ``typecheck``, ``bench``, ``eval_weights``.

Every session that imports torch installs the CPU wheel ``torch==2.13.0`` first (it lies on
this project's machines; a bare ``torch`` would pull a multi-GB CUDA build), then the project.
Set ``LMC_TORCH_SPEC`` to install another torch (e.g. a CUDA build on a GPU machine).
"""

from __future__ import annotations

import os

import nox

nox.options.sessions = ["tests"]
nox.options.reuse_existing_virtualenvs = True

TORCH = os.environ.get("LMC_TORCH_SPEC", "torch==2.13.0")
DATA = os.environ.get("LMC_KORNIA_DATA", "../shared/data")


def _install(session: nox.Session, extras: str = "test") -> None:
    session.install(TORCH)
    session.install("-e", f".[{extras}]")


@nox.session
def tests(session: nox.Session) -> None:
    """The default, fast suite (real-data tests run too when ../shared/data is present)."""
    _install(session)
    session.run("pytest", "-m", "not slow", *session.posargs)


@nox.session
def realdata(session: nox.Session) -> None:
    """Only the tests that need the real image sets in ../shared/data (or $LMC_KORNIA_DATA)."""
    _install(session)
    session.run("pytest", "-m", "realdata", *session.posargs)


@nox.session
def lint(session: nox.Session) -> None:
    """ruff check + ruff format --check."""
    session.install("ruff>=0.6")
    session.run("ruff", "check", ".")
    session.run("ruff", "format", "--check", ".")


@nox.session
def typecheck(session: nox.Session) -> None:
    """mypy on src/."""
    _install(session, "dev")
    session.run("mypy", "src/")


@nox.session
def bench(session: nox.Session) -> None:
    """Benchmarks of benchmarks/, each printing one JSON document with ratios measured in one run:
    inference (bench_core.py: eigenpairs, network, LMF against scipy's eigsh; bench_batch.py:
    batched against single calls, time and memory against N; bench_adalam.py: end to end against
    kornia's AdaLAM on real pairs, when the data is there) and training (bench_train.py: the
    step's stages at N = 500, 1000, 2000; ``nox -s bench -- --against f1bfd7b`` adds the default
    training command against that commit)."""
    _install(session)
    session.run("python", "benchmarks/bench_core.py")
    session.run("python", "benchmarks/bench_batch.py")
    if os.path.isdir(DATA):  # real pairs: LMCNet against kornia's AdaLAM, 1 and 2 threads
        session.run("python", "benchmarks/bench_adalam.py", "--data", DATA)
    session.run("python", "benchmarks/bench_train.py", *session.posargs)


@nox.session
def eval_weights(session: nox.Session) -> None:
    """The shipped weights vs every baseline on ../shared/data: docs/weights_eval.{md,json}."""
    _install(session)
    session.run("python", "benchmarks/eval_weights.py", *session.posargs)
