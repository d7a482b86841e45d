# experiments/comparison_toy.yml with seeds: [0] (the same trials when run with the same --output): a third of its
# trials, for a machine that cannot afford all 21; comparison_toy.yml has the three seeds (the reasons for its steps
# and condition grids are there).
# python -m sb3_modec compare experiments/comparison_toy_1seed.yml --output comparisons/comparison_toy
env: sb3_modec/ToyReach-v0
n_timesteps: 8000
seeds: [0]
devices: [orin, xavier_nx, nano, nano_cpu]  # simulated
budgets: derived
num_budgets: 5
episodes: 30
reference: MoDeC
methods:
  MoDeC:
    algo: modec
    config: ../zoo_configs/modec.yml
  DS-Net: {algo: dsnet, config: ../zoo_configs/dsnet.yml}
  RL-AA: {algo: rlaa, config: ../zoo_configs/rlaa.yml}
  D2NN: {algo: d2nn, config: ../zoo_configs/d2nn.yml, targets: [5, 16]}
  DRNet: {algo: drnet, config: ../zoo_configs/drnet.yml, targets: [4, 16]}
