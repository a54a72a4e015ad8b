"""The console scripts (``lmc-train``, ``lmc-eval``, ``lmc-prepare``, ``lmc-hloc-filter``).

A core ``pip install lmc_kornia`` installs them too, but their commands need an extra (Hydra,
Lightning, h5py, OpenCV). Each script here checks that its extra's packages import before it
loads the command, and otherwise exits with status 2 and the ``pip install`` line to run,
instead of a bare ``ModuleNotFoundError``.
"""

from __future__ import annotations

import contextlib
import errno
import importlib
import importlib.util
import logging
import sys
from collections.abc import Callable, Iterator

#: what each command imports, and the extra that installs it
NEEDS: dict[str, tuple[str, tuple[str, ...]]] = {
    "train": ("train", ("hydra", "omegaconf", "lightning", "torchmetrics", "h5py", "cv2")),
    "evaluate": (
        "eval,train",
        ("hydra", "omegaconf", "lightning", "torchmetrics", "h5py", "cv2", "matplotlib"),
    ),
    "prepare": ("train", ("hydra", "omegaconf", "lightning", "h5py", "cv2")),
    "hloc_filter": ("hloc,train", ("hydra", "omegaconf", "h5py", "cv2")),
}


def missing_modules(command: str) -> list[str]:
    """The modules ``command`` needs that are not installed."""
    return [m for m in NEEDS[command][1] if importlib.util.find_spec(m) is None]


def _run(command: str) -> Callable[[], None]:
    def main() -> None:
        missing = missing_modules(command)
        if missing:
            extra = NEEDS[command][0]
            print(
                f"lmc_kornia {command} needs {', '.join(missing)}, which this install lacks: "
                f'pip install "lmc_kornia[{extra}]"',
                file=sys.stderr,
            )
            sys.exit(2)
        importlib.import_module(f"lmc_kornia.cli.{command}").main()

    main.__doc__ = f"Console script of ``python -m lmc_kornia.{command}``."
    return main


train = _run("train")
evaluate = _run("evaluate")
prepare = _run("prepare")
hloc_filter = _run("hloc_filter")


@contextlib.contextmanager
def user_errors(command: str) -> Iterator[None]:
    """Exit with status 2 and ``lmc_kornia <command>: error: <message>`` on stderr, without a
    traceback, for the errors that mean a bad input or setting (``ValueError``,
    ``FileNotFoundError``) or a full disk (``ENOSPC``); anything else is a bug and keeps its
    traceback."""
    try:
        yield
    except (ValueError, FileNotFoundError) as err:
        logging.getLogger(f"lmc_kornia.{command}").debug("user error", exc_info=True)
        print(f"lmc_kornia {command}: error: {err}", file=sys.stderr)
        sys.exit(2)
    except OSError as err:
        if err.errno != errno.ENOSPC:
            raise
        print(f"lmc_kornia {command}: error: {err.strerror or err}", file=sys.stderr)
        sys.exit(2)
