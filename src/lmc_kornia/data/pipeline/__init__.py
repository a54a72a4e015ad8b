"""The data machinery: ``prepare``'s jobs and caches, the prepared-cache DataModule, batching.

``build`` (the :class:`~lmc_kornia.data.pipeline.build.Source` protocol and the prepare run),
``jobs`` (signals, shards), ``cache`` (the HDF5 cache format), ``prepared`` (the DataModule over
caches), ``mix`` (input regimes), ``stream`` (resumable training streams), ``base`` (the
DataModule over named splits), ``collate`` (padded batches).
"""
