"""``python -m lmc_kornia.evaluate``: :mod:`lmc_kornia.cli.evaluate` under its documented name."""

from lmc_kornia.cli.evaluate import main

__all__ = ["main"]

if __name__ == "__main__":
    main()
