"""The command-line tools: thin Hydra commands over the library (nothing in the library imports them).

- :mod:`~lmc_kornia.cli.train` (``python -m lmc_kornia.train``, ``lmc-train``),
- :mod:`~lmc_kornia.cli.evaluate` (``python -m lmc_kornia.evaluate``, ``lmc-eval``),
- :mod:`~lmc_kornia.cli.prepare` (``python -m lmc_kornia.prepare``, ``lmc-prepare``),
- :mod:`~lmc_kornia.cli.hloc_filter` (``python -m lmc_kornia.hloc_filter``, ``lmc-hloc-filter``),
- :mod:`~lmc_kornia.cli.entry_points`: the console scripts, each naming the extra it needs.

Their configs are the package's ``lmc_kornia/conf`` (``pkg://lmc_kornia.conf``).
"""
