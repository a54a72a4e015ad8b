# python -m lmc_kornia.prepare: images -> local features -> nearest-neighbour matches -> labels -> HDF5 cache
# source=<name> picks conf/source/<name>.yaml (its options: `python -m lmc_kornia.prepare source=<name> --cfg job`)
defaults:
  - source: detrac
  - features: sift        # local features (sift | kornia_sift | disk); putatives: the plain nearest neighbour (disk_lightglue: LightGlue's)
  - hydra: default
  - _self_

task_name: prepare
output: null              # the HDF5 cache to write (appended to; pairs already there are skipped)
max_pairs: null           # only the first this many pairs of the source
cache_eigs: null          # e.g. {k_e: 128}: store eigenpairs with each pair (default: computed on the fly)
workers: 0                # processes computing pairs in parallel (0: in the main process)
shard: null               # "i/n": only every n-th job from the i-th (one cache per shard; merge them after)
merge: null               # [a.h5, b.h5, ...]: merge these caches (e.g. shards) into output instead
progress: true

hydra:
  help:
    app_name: python -m lmc_kornia.prepare
    template: |-
      python -m lmc_kornia.prepare: a data source -> local features -> nearest-neighbour putatives ->
      labels -> an HDF5 training cache (resumable; SIGTERM-safe; shard=i/n, merge=[...]).

      A source's options: python -m lmc_kornia.prepare source=<name> --cfg job

      Config groups (group=option):
      $APP_CONFIG_GROUPS

      Examples:
        python -m lmc_kornia.prepare source=scenes root=train_scenes output=scenes.h5 workers=2
        python -m lmc_kornia.prepare source=colmap sparse=sparse/0 images=images output=colmap.h5

      == Config ==
      Override anything in the config (foo.bar=value)

      $CONFIG
