# Caches of python -m lmc_kornia.prepare source=scenes|colmap|pairs: real posed pairs, epipolar labels
_target_: lmc_kornia.data.PreparedDataModule
train: null               # a cache or a list of them
val: null                 # validation caches of held-back scenes (model selection, threshold tuning)
test: null
features: false           # LMCNet-F features (pose-sift models)
batch_size: 8
num_workers: 1
max_rows: [256, 1024]     # a random subset of at most this many matches per pair, the cap drawn per batch
mix: {}                   # inputs at every inlier ratio (lmc_kornia.data.pipeline.mix.InlierMix; null: raw putatives)
roll: null                # in-plane turns of training pairs, e.g. {prob: 0.5, max_deg: 180} (lmc_kornia.data.pipeline.augment)
synthetic: null           # e.g. {size: 2000, mode: static, n_range: [256, 1024]} mixed into training
seed: ${oc.select:seed,0}
val_seed: 0               # regimes of the val/test pairs: the same inputs whatever the run's seed
# eigenpairs of training batches computed in the data workers, with the model's graph settings
eig:
  k_e: ${oc.select:model.k_e,32}
  knn: ${oc.select:model.knn,8}
  sigma: ${oc.select:model.sigma,0.1}
  min_weight: ${oc.select:model.min_weight,0.05}
  laplacian: ${oc.select:model.laplacian,reference}
