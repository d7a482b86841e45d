# Does a larger L_RG weight (eq. 9) make MoDeC's one-module subnetworks better on the toy env? MoDeC at K = 1 is what
# loses the toy comparisons (docs/results/baselines_toy.md, ablations_toy.md). The toy entry's rg_weight 1.0 against
# 4.0, same seeds, with random modules of the 1.0 model for scale. The MoDeC trials are ablations_toy.yml's (same
# algorithm, config and overrides, hence the same trial names): with that experiment's trials in --output, only the
# rg_weight 4.0 trials train. Result: docs/results/rg_weight_toy.md.
env: sb3_modec/ToyReach-v0
n_timesteps: 8000
seeds: [0, 1, 2]
devices: [orin, nano_cpu]  # simulated
budgets: derived
num_budgets: 5
episodes: 30
reference: MoDeC
methods:
  MoDeC: {algo: modec, config: ../zoo_configs/modec.yml}
  MoDeC rg4: {algo: modec, config: ../zoo_configs/modec.yml, hyperparams: {rg_weight: 4.0}}
  random modules: {algo: modec, config: ../zoo_configs/modec.yml, selector: random}
