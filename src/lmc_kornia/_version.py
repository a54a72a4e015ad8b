"""The installed package's version (a leaf module: the root and the weight files read it)."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("lmc_kornia")
except PackageNotFoundError:  # a source tree on sys.path without an install
    __version__ = "0+unknown"
