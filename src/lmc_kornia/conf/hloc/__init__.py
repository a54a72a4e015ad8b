"""The config of python -m lmc_kornia.hloc_filter (a package, so that its console script finds it)."""
