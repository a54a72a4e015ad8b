"""Hydra configs of lmc_kornia (a package so that console scripts and installed wheels find them)."""
