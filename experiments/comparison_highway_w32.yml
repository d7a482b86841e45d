# The paper's Table 1 on the driving suite (highway, intersection, racetrack, merge, roundabout; 5 Hz decisions) with
# 32-wide modules, where capacity binds: MoDeC against the four baselines, with MoDeC's full net and random modules
# as reference columns (they share MoDeC's trial), on one seed.
# python -m sb3_modec compare experiments/comparison_highway_w32.yml --output comparisons/comparison_highway_w32
#
# Why 32 wide: docs/results/highway_capacity_probe.md. After 40000 steps a 4 x 4 x 128 MoDeC solves highway with
# random modules at K = 1 (90%): capacity does not bind. A 4 x 4 x 32 one reaches 100% with the full net there,
# against 0% for random modules at K = 1-8 and 70-80% for pi_ms.
# Scale: sized for one session of the 2-core machine, not the paper's. Every method trains 40000 env steps (MoDeC
# 28000 / 8000 / 4000), its full-capacity pass at about the multiply-adds of MoDeC's 4 x 4 x 32 actor (31,008 on this
# env): DS-Net's and RL-AA's widest actor [112, 112, 112] (30,800 and 30,752 with their 16-wide gates; a wider gate
# leaves no configuration that fits K = 1), D2NN's modules 32 wide (31,072, target 4) and DRNet's nodes 41 wide
# (30,914, target 5: its cheapest configuration costs more than 4/16 of the full pass at this size). 5 trials, 2 at
# a time. One simulated board (orin), 3 budgets derived from MoDeC's calibration, 30 episodes (6 per scenario) per
# cell. Results: docs/results/comparison_highway_w32.md.
env: sb3_modec/HighwaySuite-v0
n_timesteps: 40000
seeds: [0]
devices: [orin]  # simulated; the host rows need a quiet machine
budgets: derived
num_budgets: 3
episodes: 30
reference: MoDeC
methods:
  MoDeC:
    algo: modec
    config: ../zoo_configs/modec.yml
    hyperparams: &modec
      pretrain_steps: 28000
      joint_steps: 8000
      distill_steps: 4000
      policy_kwargs: "dict(module_width=32, net_arch=[256, 256])"
  MoDeC (full net): {algo: modec, config: ../zoo_configs/modec.yml, hyperparams: *modec, selector: full}
  MoDeC (random modules): {algo: modec, config: ../zoo_configs/modec.yml, hyperparams: *modec, selector: random}
  DS-Net:
    algo: dsnet
    config: ../zoo_configs/dsnet.yml
    hyperparams: {policy_kwargs: "dict(actor_arch=[112, 112, 112], gate_arch=[16], net_arch=[256, 256])"}
  RL-AA:
    algo: rlaa
    config: ../zoo_configs/rlaa.yml
    hyperparams: {policy_kwargs: "dict(actor_arch=[112, 112, 112], gate_arch=[16], net_arch=[256, 256])"}
  D2NN:
    algo: d2nn
    config: ../zoo_configs/d2nn.yml
    targets: [4]
    hyperparams: {policy_kwargs: "dict(module_width=32, net_arch=[256, 256])"}
  DRNet:
    algo: drnet
    config: ../zoo_configs/drnet.yml
    targets: [5]
    hyperparams: {policy_kwargs: "dict(node_width=41, net_arch=[256, 256])"}
