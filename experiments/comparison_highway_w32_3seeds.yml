# The paper's Table 1 on the driving suite (highway, intersection, racetrack, merge, roundabout; 5 Hz decisions) with
# 32-wide modules, where capacity binds, over 3 seeds: MoDeC against the four baselines, with MoDeC's full net and
# random modules as reference columns (they share MoDeC's trial).
# python -m sb3_modec compare experiments/comparison_highway_w32_3seeds.yml --output comparisons/comparison_highway_w32_3seeds
#
# The methods and widths of comparison_highway_w32.yml (one seed, 40000 steps; see its header for why 32 wide and
# each method's multiply-adds), at fewer steps: every method trains 25000 env steps (MoDeC 17500 / 5000 / 2500, the
# same 70 / 20 / 10 split), 2 trials at a time. Sized for about 90 minutes from that page's fast-VM trial times; the
# 15 trials took about 5 hours of both cores on the slower VM of the results page (a rerun continues from the
# finished ones).
# One simulated board (orin), 3 budgets derived from MoDeC's calibration, 30 episodes (6 per scenario) per cell and
# seed. Results: docs/results/comparison_highway_w32_3seeds.md.
env: sb3_modec/HighwaySuite-v0
n_timesteps: 25000
seeds: [0, 1, 2]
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
      pretrain_steps: 17500
      joint_steps: 5000
      distill_steps: 2500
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
