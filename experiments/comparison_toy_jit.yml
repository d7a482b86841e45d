# The host rows of experiments/comparison_toy.yml on the host's deployment runtime (host:jit, the compiled backend:
# every method, MoDeC and the four baselines, one numba call per step on its export's weights; their ONNX Runtime
# rows: comparison_toy_host.yml). The same methods and seeds as comparison_toy.yml, hence the same trials when run
# with the same --output (after it, this file trains nothing). Run it on a quiet machine: host timings are measured.
# python -m sb3_modec compare experiments/comparison_toy_jit.yml --output comparisons/comparison_toy
# The condition grids are comparison_toy.yml's (see the reasons there).
env: sb3_modec/ToyReach-v0
n_timesteps: 8000
seeds: [0, 1, 2]
devices: [host:jit]  # measured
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
