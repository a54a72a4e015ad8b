"""``python -m lmc_kornia.train``: :mod:`lmc_kornia.cli.train` under its documented name."""

from lmc_kornia.cli.train import main

__all__ = ["main"]

if __name__ == "__main__":
    main()
