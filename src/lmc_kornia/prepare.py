"""``python -m lmc_kornia.prepare``: :mod:`lmc_kornia.cli.prepare` under its documented name."""

from lmc_kornia.cli.prepare import main

__all__ = ["main"]

if __name__ == "__main__":
    main()
