# The paper's Table 1 over seeds on the toy env: MoDeC against the four baselines (DS-Net, RL-AA: one model per seed;
# D2NN, DRNet: one model per seed and target_budget), on the simulated boards.
# python -m sb3_modec compare experiments/comparison_toy.yml --output comparisons/comparison_toy
# Host rows: experiments/comparison_toy_host.yml (the same methods and seeds, hence the same trials with the same
# --output), on a quiet machine: host timings are measured.
# Condition grids (targets = target_budget, a pass cost of K / 16 of the full net): two per method, as in
# docs/results/baselines_toy.md, to keep the cost at 2 trainings per seed for each per-condition method (one training
# per target): D2NN [5, 16] (chosen when an earlier cost model made 5 its smallest feasible target; train.py now
# accepts targets from 2 on, its cheapest configuration being a single module), DRNet [4, 16]; 16 is full capacity.
# Intermediate targets would add a training per seed each and little information on this env, which does not need
# capacity (every baseline configuration reached 100% success in baselines_toy.md).
env: sb3_modec/ToyReach-v0
# 8000 env steps, the toy zoo entries' (MoDeC's phases from zoo_configs/modec.yml: 5000 / 2000 / 1000). An earlier
# run at 4000 steps (half the phases) left MoDeC at 15-34% evaluated success: see docs/results/comparison_toy.md's
# history. 21 trainings at 8000 steps take about an hour on the 2-core machine with nothing beside them.
n_timesteps: 8000
seeds: [0, 1, 2]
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
