"""The datasets: each module reads one format, labels its pairs and, where ``prepare`` takes it,
defines its :class:`~lmc_kornia.data.pipeline.build.Source` (``conf/source/<name>.yaml``).

``synthetic`` (simulated two-view pairs, the default training data; ``synthetic_module``: their
datasets and DataModule), ``scenes`` (real posed
scenes), ``colmap`` (COLMAP models), ``pairs`` (SuperGlue pairs files), ``warps`` (homography
warps), ``detrac`` and ``davis`` (dynamic scenes), ``mismatch`` (the mismatch-removal benchmark),
``oanet`` (OANet's YFCC/SUN3D dumps); ``sources``: what the image-pair sources share.
"""
