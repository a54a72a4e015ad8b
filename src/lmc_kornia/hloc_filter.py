"""``python -m lmc_kornia.hloc_filter``: :mod:`lmc_kornia.cli.hloc_filter` under its documented name."""

from lmc_kornia.cli.hloc_filter import main

__all__ = ["main"]

if __name__ == "__main__":
    main()
