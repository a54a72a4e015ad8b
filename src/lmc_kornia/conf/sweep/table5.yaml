# @package _global_
# The paper's Table 5 as one sweep: every ablation variant, from scratch, at one small budget, two
# seeds, on the real-scene caches of the v3 recipe (data/README.md gives the prepare commands):
#   python -m lmc_kornia.train +sweep=table5
# Runs go to outputs/table5/<variant>/seed<seed>; the same command again continues a killed sweep
# (ckpt_path=auto: finished runs are skipped, an interrupted one resumes from its last.ckpt). Then
#   python -m lmc_kornia.evaluate +eval_experiment=ablations sweep_dir=outputs/table5
# writes the table (docs/ablations.md). The budget was chosen by measurement (docs/ablations.md).
defaults:
  - override /data: scenes
hydra:
  mode: MULTIRUN
  sweep:
    dir: outputs/table5
    subdir: ${task_name}/seed${seed}
  sweeper:
    params:
      +experiment: ablation_baseline,ablation_cr,ablation_full,ablation_ke16,ablation_ke64
      seed: 0,1
ckpt_path: auto
data:
  train:
    - ${oc.env:LMC_PREPARED,outputs/prepared}/v3_train.h5
    - ${oc.env:LMC_PREPARED,outputs/prepared}/v3_internet.h5
  val: ${oc.env:LMC_PREPARED,outputs/prepared}/v3_val.h5
  test: ${oc.env:LMC_PREPARED,outputs/prepared}/v3_val.h5
  mix: null              # the raw nearest-neighbour putatives, as the paper's YFCC100M inputs
  max_rows: 256          # every training pair cut to 256 matches (the paper: 2000), the budget's main lever
  batch_size: 8
  num_workers: 1
lmf: null                # no LMF reference line in the validations (the evaluation has its own)
# the geometric loss starts at step 20000 (conf/loss/default.yaml), past this budget: BCE alone
trainer:
  max_steps: 600
  val_check_interval: 300
  enable_progress_bar: false
callbacks:
  last_checkpoint:
    every_n_train_steps: 100
